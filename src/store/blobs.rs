//! Content-addressed blob store on the local disk: `blobs/sha256/ab/cd/<hash>`.
//! Uploads are written to a temp file while hashing, fsynced, then renamed into place.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tokio::sync::{OwnedRwLockReadGuard, OwnedRwLockWriteGuard, RwLock};

#[derive(Clone)]
pub struct BlobStore {
    root: PathBuf,
    tmp: PathBuf,
    thumbnails: PathBuf,
    features: PathBuf,
    renders: PathBuf,
    /// Uploads hold it shared from rename to commit; the sweeper holds it alone, so it never
    /// removes a blob whose row is about to be committed.
    gc: Arc<RwLock<()>>,
}

/// An upload being written: a temp file and the running hash.
pub struct TempBlob {
    pub path: PathBuf,
    file: tokio::fs::File,
    hasher: Sha256,
    pub size: u64,
    head: Vec<u8>,
}

/// A fully written, fsynced upload, not yet in its content-addressed place.
#[derive(Debug)]
pub struct WrittenBlob {
    pub path: PathBuf,
    pub sha256: String,
    pub size: u64,
    /// The first bytes, for sniffing the type.
    pub head: Vec<u8>,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SweepReport {
    pub orphan_blobs: usize,
    pub temp_files: usize,
}

const HEAD_LEN: usize = 64;

/// Bytes free to unprivileged writers on the file system holding `path` (statvfs).
pub fn free_bytes(path: &Path) -> std::io::Result<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes())
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid NUL-terminated path and `st` a writable statvfs.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

impl BlobStore {
    /// Bytes free where uploads are written.
    pub fn free_bytes(&self) -> std::io::Result<u64> {
        free_bytes(&self.tmp)
    }
}

impl TempBlob {
    pub async fn write(&mut self, chunk: &[u8]) -> std::io::Result<()> {
        if self.head.len() < HEAD_LEN {
            let take = (HEAD_LEN - self.head.len()).min(chunk.len());
            self.head.extend_from_slice(&chunk[..take]);
        }
        self.hasher.update(chunk);
        self.size += chunk.len() as u64;
        self.file.write_all(chunk).await
    }

    pub async fn finish(mut self) -> std::io::Result<WrittenBlob> {
        self.file.flush().await?;
        self.file.sync_all().await?;
        Ok(WrittenBlob {
            path: self.path,
            sha256: hex::encode(self.hasher.finalize()),
            size: self.size,
            head: self.head,
        })
    }
}

impl BlobStore {
    pub async fn open(data_dir: &Path) -> std::io::Result<Self> {
        let store = Self {
            root: data_dir.join("blobs").join("sha256"),
            tmp: data_dir.join("blobs").join("tmp"),
            thumbnails: data_dir.join("thumbnails"),
            features: data_dir.join("features"),
            renders: data_dir.join("renders"),
            gc: Arc::new(RwLock::new(())),
        };
        for dir in [
            &store.root,
            &store.tmp,
            &store.thumbnails,
            &store.features,
            &store.renders,
        ] {
            tokio::fs::create_dir_all(dir).await?;
        }
        Ok(store)
    }

    pub async fn begin(&self) -> std::io::Result<TempBlob> {
        let path = self.tmp.join(format!("{}.part", uuid::Uuid::new_v4()));
        let file = tokio::fs::File::create(&path).await?;
        Ok(TempBlob {
            path,
            file,
            hasher: Sha256::new(),
            size: 0,
            head: Vec::with_capacity(HEAD_LEN),
        })
    }

    pub fn path(&self, sha256: &str) -> PathBuf {
        self.root
            .join(&sha256[..2])
            .join(&sha256[2..4])
            .join(sha256)
    }

    pub fn thumbnail_path(&self, sha256: &str) -> PathBuf {
        self.thumbnails
            .join(&sha256[..2])
            .join(format!("{sha256}.jpg"))
    }

    pub async fn upload_guard(&self) -> OwnedRwLockReadGuard<()> {
        self.gc.clone().read_owned().await
    }

    pub async fn gc_guard(&self) -> OwnedRwLockWriteGuard<()> {
        self.gc.clone().write_owned().await
    }

    /// Moves a written upload into its content-addressed place (a no-op if the same bytes are there).
    pub async fn persist(&self, blob: &WrittenBlob) -> std::io::Result<PathBuf> {
        let dest = self.path(&blob.sha256);
        let dir = dest.parent().expect("blob path has a parent");
        tokio::fs::create_dir_all(dir).await?;
        if tokio::fs::try_exists(&dest).await? {
            tokio::fs::remove_file(&blob.path).await?;
        } else {
            tokio::fs::rename(&blob.path, &dest).await?;
            sync_dir(dir).await?;
        }
        Ok(dest)
    }

    pub async fn discard(&self, path: &Path) {
        let _ = tokio::fs::remove_file(path).await;
    }

    /// Removes a blob and its thumbnail. The caller holds the gc guard and has checked that no row refers to it.
    pub async fn remove(&self, sha256: &str) -> std::io::Result<()> {
        for path in [self.path(sha256), self.thumbnail_path(sha256)] {
            match tokio::fs::remove_file(&path).await {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    pub async fn write_thumbnail(&self, sha256: &str, jpeg: &[u8]) -> std::io::Result<PathBuf> {
        let dest = self.thumbnail_path(sha256);
        let dir = dest.parent().expect("thumbnail path has a parent");
        tokio::fs::create_dir_all(dir).await?;
        self.write_atomically("thumb", jpeg, &dest, false).await?;
        Ok(dest)
    }

    /// A cached picture, named by the hash of everything drawn in it.
    pub fn render_path(&self, key: &str, extension: &str) -> PathBuf {
        self.renders
            .join(&key[..2])
            .join(format!("{key}.{extension}"))
    }

    /// Writes a picture into the cache atomically.
    pub async fn write_render(
        &self,
        key: &str,
        extension: &str,
        bytes: &[u8],
    ) -> std::io::Result<PathBuf> {
        let dest = self.render_path(key, extension);
        let dir = dest.parent().expect("render path has a parent");
        tokio::fs::create_dir_all(dir).await?;
        self.write_atomically("render", bytes, &dest, false).await?;
        Ok(dest)
    }

    /// Keeps the picture cache under `max_bytes`, dropping the least recently written first.
    pub async fn trim_renders(&self, max_bytes: u64) -> std::io::Result<usize> {
        let dir = self.renders.clone();
        tokio::task::spawn_blocking(move || {
            let mut files: Vec<(std::time::SystemTime, u64, PathBuf)> = walk_files(&dir)?
                .into_iter()
                .filter_map(|p| {
                    let m = std::fs::metadata(&p).ok()?;
                    Some((m.modified().ok()?, m.len(), p))
                })
                .collect();
            let mut total: u64 = files.iter().map(|f| f.1).sum();
            files.sort();
            let mut removed = 0;
            for (_, len, path) in files {
                if total <= max_bytes {
                    break;
                }
                if std::fs::remove_file(&path).is_ok() {
                    total -= len;
                    removed += 1;
                }
            }
            Ok(removed)
        })
        .await
        .map_err(std::io::Error::other)?
    }

    /// A photo's features file (keypoints and descriptors), written once by the index task.
    pub fn features_path(&self, image_id: i64) -> PathBuf {
        self.features.join(format!("{image_id}.feat"))
    }

    /// Writes atomically: a reader sees the old file or the new one, never half of one.
    pub async fn write_features(&self, image_id: i64, bytes: Vec<u8>) -> std::io::Result<()> {
        self.write_atomically("feat", &bytes, &self.features_path(image_id), true)
            .await
    }

    /// Writes `bytes` to a temp file and renames it onto `dest`, so a reader sees the old file
    /// or the new one. On any failure (a full disk mid-write, say) the temp file is removed.
    async fn write_atomically(
        &self,
        kind: &str,
        bytes: &[u8],
        dest: &Path,
        sync: bool,
    ) -> std::io::Result<()> {
        let tmp = self.tmp.join(format!("{}.{kind}", uuid::Uuid::new_v4()));
        let written = async {
            let mut file = tokio::fs::File::create(&tmp).await?;
            file.write_all(bytes).await?;
            // tokio hands writes to a blocking thread: flush surfaces their errors here.
            file.flush().await?;
            if sync {
                file.sync_all().await?;
            }
            drop(file);
            tokio::fs::rename(&tmp, dest).await
        }
        .await;
        if written.is_err() {
            let _ = tokio::fs::remove_file(&tmp).await;
        }
        written
    }

    /// Removes the features of photos that no longer exist.
    pub async fn sweep_features(&self, existing: &HashSet<i64>) -> std::io::Result<usize> {
        let mut removed = 0;
        for path in walk_files(&self.features)? {
            let id = path
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.parse::<i64>().ok());
            if id.is_none_or(|id| !existing.contains(&id)) {
                tokio::fs::remove_file(&path).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }

    /// Removes blobs no row refers to and stale temp files, both older than `grace`.
    /// The caller holds the gc guard.
    pub async fn sweep(
        &self,
        referenced: &HashSet<String>,
        grace: Duration,
    ) -> std::io::Result<SweepReport> {
        let root = self.root.clone();
        let tmp = self.tmp.clone();
        let thumbs = self.thumbnails.clone();
        let referenced = referenced.clone();
        tokio::task::spawn_blocking(move || {
            let cutoff = SystemTime::now()
                .checked_sub(grace)
                .unwrap_or(SystemTime::UNIX_EPOCH);
            let old = |path: &Path| {
                std::fs::metadata(path)
                    .and_then(|m| m.modified())
                    .map(|t| t <= cutoff)
                    .unwrap_or(false)
            };
            let mut report = SweepReport::default();
            for path in walk_files(&root)? {
                let name = path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or_default();
                if !referenced.contains(name) && old(&path) {
                    std::fs::remove_file(&path)?;
                    report.orphan_blobs += 1;
                }
            }
            for path in walk_files(&thumbs)? {
                let stem = path
                    .file_stem()
                    .and_then(|n| n.to_str())
                    .unwrap_or_default();
                if !referenced.contains(stem) && old(&path) {
                    std::fs::remove_file(&path)?;
                }
            }
            for path in walk_files(&tmp)? {
                if old(&path) {
                    std::fs::remove_file(&path)?;
                    report.temp_files += 1;
                }
            }
            Ok(report)
        })
        .await
        .map_err(std::io::Error::other)?
    }
}

fn walk_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let entries = match std::fs::read_dir(&dir) {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(e),
        };
        for entry in entries {
            let entry = entry?;
            if entry.file_type()?.is_dir() {
                stack.push(entry.path());
            } else {
                out.push(entry.path());
            }
        }
    }
    Ok(out)
}

async fn sync_dir(dir: &Path) -> std::io::Result<()> {
    let dir = dir.to_path_buf();
    tokio::task::spawn_blocking(move || std::fs::File::open(dir)?.sync_all())
        .await
        .map_err(std::io::Error::other)?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn write_persist_and_sweep() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(dir.path()).await.unwrap();
        let mut tmp = store.begin().await.unwrap();
        tmp.write(b"hello ").await.unwrap();
        tmp.write(b"world").await.unwrap();
        let written = tmp.finish().await.unwrap();
        assert_eq!(
            written.sha256,
            "b94d27b9934d3e08a52e52d7da7dabfac484efe37a5380ee9088f7ace2efcde9"
        );
        assert_eq!(written.head, b"hello world");
        let dest = store.persist(&written).await.unwrap();
        assert_eq!(std::fs::read(&dest).unwrap(), b"hello world");

        // A referenced blob survives; an unreferenced one goes, but only once past the grace.
        let mut refs = HashSet::new();
        refs.insert(written.sha256.clone());
        let kept = store.sweep(&refs, Duration::ZERO).await.unwrap();
        assert_eq!(kept.orphan_blobs, 0);
        assert!(dest.exists());
        let young = store
            .sweep(&HashSet::new(), Duration::from_secs(3600))
            .await
            .unwrap();
        assert_eq!(young.orphan_blobs, 0);
        let swept = store.sweep(&HashSet::new(), Duration::ZERO).await.unwrap();
        assert_eq!(swept.orphan_blobs, 1);
        assert!(!dest.exists());
    }

    #[tokio::test]
    async fn a_failed_atomic_write_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::open(dir.path()).await.unwrap();
        // A rename onto a non-empty directory fails after the bytes were written.
        let dest = store.features_path(7);
        std::fs::create_dir_all(dest.join("in-the-way")).unwrap();
        assert!(store.write_features(7, vec![1, 2, 3]).await.is_err());
        assert_eq!(std::fs::read_dir(&store.tmp).unwrap().count(), 0);
        std::fs::remove_dir_all(&dest).unwrap();
        store.write_features(7, vec![1, 2, 3]).await.unwrap();
        assert_eq!(std::fs::read(&dest).unwrap(), [1, 2, 3]);
        assert_eq!(std::fs::read_dir(&store.tmp).unwrap().count(), 0);
    }
}

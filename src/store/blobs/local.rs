//! The local folder under the data directory: `blobs/sha256/ab/cd/<hash>` for photos,
//! `thumbnails/ab/<hash>.jpg`, `features/<image id>.feat`, `renders/ab/<key>.<ext>`, and
//! `blobs/tmp` for spools and atomic writes, `uploads/<id>` for resumable uploads in progress.
//! Spools are fsynced, then renamed into place.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use async_trait::async_trait;
use futures_util::StreamExt;
use tokio::io::AsyncWriteExt;
use tokio::sync::{OwnedRwLockReadGuard, OwnedRwLockWriteGuard, RwLock};

use super::{
    written_from, Blob, BlobStore, LocalFile, Reading, SweepReport, TempBlob, UploadFile,
    WrittenBlob,
};

#[derive(Clone)]
pub struct LocalFolder {
    root: PathBuf,
    tmp: PathBuf,
    thumbnails: PathBuf,
    features: PathBuf,
    renders: PathBuf,
    uploads: PathBuf,
    gc: Arc<RwLock<()>>,
}

impl LocalFolder {
    pub async fn open(data_dir: &Path) -> std::io::Result<Self> {
        let store = Self {
            root: data_dir.join("blobs").join("sha256"),
            tmp: data_dir.join("blobs").join("tmp"),
            thumbnails: data_dir.join("thumbnails"),
            features: data_dir.join("features"),
            renders: data_dir.join("renders"),
            uploads: data_dir.join("uploads"),
            gc: Arc::new(RwLock::new(())),
        };
        for dir in [
            &store.root,
            &store.tmp,
            &store.thumbnails,
            &store.features,
            &store.renders,
            &store.uploads,
        ] {
            tokio::fs::create_dir_all(dir).await?;
        }
        Ok(store)
    }

    /// Where `blob` lies in the folder.
    fn place(&self, blob: Blob<'_>) -> PathBuf {
        match blob {
            Blob::Photo(sha256) => self
                .root
                .join(&sha256[..2])
                .join(&sha256[2..4])
                .join(sha256),
            Blob::Thumbnail(sha256) => self
                .thumbnails
                .join(&sha256[..2])
                .join(format!("{sha256}.jpg")),
            Blob::Features(image_id) => self.features.join(format!("{image_id}.feat")),
            Blob::Picture { key, extension } => self
                .renders
                .join(&key[..2])
                .join(format!("{key}.{extension}")),
            Blob::Upload(id) => self.uploads.join(id),
        }
    }

    /// Writes `bytes` to a temp file and renames it onto `dest`, so a reader sees the old file
    /// or the new one. On any failure (a full disk mid-write, say) the temp file is removed.
    /// Features are fsynced (the index task's result); caches are not.
    async fn write_atomically(&self, bytes: &[u8], dest: &Path, sync: bool) -> std::io::Result<()> {
        if let Some(dir) = dest.parent() {
            tokio::fs::create_dir_all(dir).await?;
        }
        let tmp = self.tmp.join(format!("{}.put", uuid::Uuid::new_v4()));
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
}

#[async_trait]
impl BlobStore for LocalFolder {
    async fn begin(&self) -> std::io::Result<TempBlob> {
        TempBlob::create(self.tmp.join(format!("{}.part", uuid::Uuid::new_v4()))).await
    }

    async fn persist(&self, blob: &WrittenBlob) -> std::io::Result<()> {
        let dest = self.place(Blob::Photo(&blob.sha256));
        let dir = dest.parent().expect("blob path has a parent");
        tokio::fs::create_dir_all(dir).await?;
        if tokio::fs::try_exists(&dest).await? {
            tokio::fs::remove_file(&blob.spool).await?;
        } else {
            tokio::fs::rename(&blob.spool, &dest).await?;
            sync_dir(dir).await?;
        }
        Ok(())
    }

    async fn put(&self, blob: Blob<'_>, bytes: Vec<u8>) -> std::io::Result<()> {
        let sync = matches!(blob, Blob::Features(_) | Blob::Photo(_));
        self.write_atomically(&bytes, &self.place(blob), sync).await
    }

    async fn read(&self, blob: Blob<'_>) -> std::io::Result<Option<Reading>> {
        let file = match tokio::fs::File::open(self.place(blob)).await {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e),
        };
        let len = file.metadata().await?.len();
        Ok(Some(Reading {
            len,
            chunks: tokio_util::io::ReaderStream::new(file).boxed(),
        }))
    }

    async fn local_file(&self, blob: Blob<'_>) -> std::io::Result<LocalFile> {
        let path = self.place(blob);
        if !tokio::fs::try_exists(&path).await? {
            return Err(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("{blob:?} is not stored"),
            ));
        }
        Ok(LocalFile { path })
    }

    async fn exists(&self, blob: Blob<'_>) -> std::io::Result<bool> {
        tokio::fs::try_exists(self.place(blob)).await
    }

    async fn remove(&self, blob: Blob<'_>) -> std::io::Result<()> {
        match tokio::fs::remove_file(self.place(blob)).await {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e),
        }
    }

    async fn upload_guard(&self) -> OwnedRwLockReadGuard<()> {
        self.gc.clone().read_owned().await
    }

    async fn gc_guard(&self) -> OwnedRwLockWriteGuard<()> {
        self.gc.clone().write_owned().await
    }

    fn spool_free_bytes(&self) -> std::io::Result<u64> {
        free_bytes(&self.tmp)
    }

    /// Keeps the picture cache under `max_bytes`, dropping the least recently written first.
    async fn trim_pictures(&self, max_bytes: u64) -> std::io::Result<usize> {
        let dir = self.renders.clone();
        tokio::task::spawn_blocking(move || trim_folder(&dir, max_bytes, None))
            .await
            .map_err(std::io::Error::other)?
    }

    async fn extend_upload(&self, id: &str, offset: u64) -> std::io::Result<UploadFile> {
        let path = self.place(Blob::Upload(id));
        let file = tokio::fs::OpenOptions::new()
            .create(offset == 0)
            .append(true)
            .open(&path)
            .await?;
        let len = file.metadata().await?.len();
        if len != offset {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("the upload holds {len} bytes, not {offset}"),
            ));
        }
        Ok(UploadFile { file, len })
    }

    async fn upload_len(&self, id: &str) -> std::io::Result<Option<u64>> {
        match tokio::fs::metadata(self.place(Blob::Upload(id))).await {
            Ok(m) => Ok(Some(m.len())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    async fn complete_upload(&self, id: &str) -> std::io::Result<WrittenBlob> {
        let spool = self.tmp.join(format!("{}.part", uuid::Uuid::new_v4()));
        tokio::fs::rename(self.place(Blob::Upload(id)), &spool).await?;
        written_from(spool).await
    }

    async fn sweep_uploads(&self, existing: &HashSet<String>) -> std::io::Result<usize> {
        let mut removed = 0;
        for path in walk_files(&self.uploads)? {
            let id = path
                .file_name()
                .and_then(|s| s.to_str())
                .unwrap_or_default();
            if !existing.contains(id) {
                tokio::fs::remove_file(&path).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }

    /// Removes the features of photos that no longer exist.
    async fn sweep_features(&self, existing: &HashSet<i64>) -> std::io::Result<usize> {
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
    async fn sweep(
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

/// Keeps the files under `dir` under `max_bytes` in all, the least recently written first out;
/// files written at or after `spare_since` (in use) stay whatever the total.
pub(super) fn trim_folder(
    dir: &Path,
    max_bytes: u64,
    spare_since: Option<SystemTime>,
) -> std::io::Result<usize> {
    let mut files: Vec<(SystemTime, u64, PathBuf)> = walk_files(dir)?
        .into_iter()
        .filter_map(|p| {
            let m = std::fs::metadata(&p).ok()?;
            Some((m.modified().ok()?, m.len(), p))
        })
        .collect();
    let mut total: u64 = files.iter().map(|f| f.1).sum();
    files.sort();
    let mut removed = 0;
    for (written, len, path) in files {
        if total <= max_bytes || spare_since.is_some_and(|t| written >= t) {
            break;
        }
        if std::fs::remove_file(&path).is_ok() {
            total -= len;
            removed += 1;
        }
    }
    Ok(removed)
}

/// Bytes free to unprivileged writers on the file system holding `path` (statvfs).
fn free_bytes(path: &Path) -> std::io::Result<u64> {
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

pub(super) fn walk_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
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
        let store = LocalFolder::open(dir.path()).await.unwrap();
        let mut tmp = store.begin().await.unwrap();
        tmp.write(b"hello ").await.unwrap();
        tmp.write(b"world").await.unwrap();
        let written = tmp.finish().await.unwrap();
        assert_eq!(
            written.sha256,
            "b94d27b9934d3e08a52e52d7da7dabfac484efe37a5380ee9088f7ace2efcde9"
        );
        assert_eq!(written.head, b"hello world");
        store.persist(&written).await.unwrap();
        let dest = store
            .local_file(Blob::Photo(&written.sha256))
            .await
            .unwrap();
        let dest = dest.path().to_path_buf();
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
        let store = LocalFolder::open(dir.path()).await.unwrap();
        // A rename onto a non-empty directory fails after the bytes were written.
        let dest = store.place(Blob::Features(7));
        std::fs::create_dir_all(dest.join("in-the-way")).unwrap();
        assert!(store.put(Blob::Features(7), vec![1, 2, 3]).await.is_err());
        assert_eq!(std::fs::read_dir(&store.tmp).unwrap().count(), 0);
        std::fs::remove_dir_all(&dest).unwrap();
        store.put(Blob::Features(7), vec![1, 2, 3]).await.unwrap();
        assert_eq!(std::fs::read(&dest).unwrap(), [1, 2, 3]);
        assert_eq!(std::fs::read_dir(&store.tmp).unwrap().count(), 0);
    }

    #[tokio::test]
    async fn a_blob_reads_back_by_name_and_no_spool_outlives_its_upload() {
        let dir = tempfile::tempdir().unwrap();
        let store = LocalFolder::open(dir.path()).await.unwrap();
        let spools = || std::fs::read_dir(&store.tmp).unwrap().count();

        // An upload cut short, and one refused after it was written: no spool is left.
        let mut cut = store.begin().await.unwrap();
        cut.write(b"half a photo").await.unwrap();
        assert_eq!(spools(), 1);
        drop(cut);
        assert_eq!(spools(), 0);
        let mut refused = store.begin().await.unwrap();
        refused.write(b"not a photo").await.unwrap();
        drop(refused.finish().await.unwrap());
        assert_eq!(spools(), 0);

        // A persisted one is read back whole, as a stream and as a file; removed, it is gone.
        let mut kept = store.begin().await.unwrap();
        kept.write(b"a photo").await.unwrap();
        let written = kept.finish().await.unwrap();
        store.persist(&written).await.unwrap();
        let sha256 = written.sha256.clone();
        let photo = Blob::Photo(&sha256);
        drop(written);
        assert_eq!(spools(), 0);
        let reading = store.read(photo).await.unwrap().unwrap();
        assert_eq!(reading.len, 7);
        assert_eq!(reading.bytes().await.unwrap(), b"a photo");
        let file = store.local_file(photo).await.unwrap();
        assert_eq!(std::fs::read(file.path()).unwrap(), b"a photo");
        store.remove(photo).await.unwrap();
        assert!(!store.exists(photo).await.unwrap());
        assert!(store.read(photo).await.unwrap().is_none());
        let missing = store.local_file(photo).await.unwrap_err();
        assert_eq!(missing.kind(), std::io::ErrorKind::NotFound);
        store.remove(photo).await.unwrap();

        // Derived blobs are named apart: a thumbnail is not the photo.
        store
            .put(Blob::Thumbnail("ab".repeat(32).as_str()), vec![1])
            .await
            .unwrap();
        assert!(!store.exists(Blob::Photo(&"ab".repeat(32))).await.unwrap());
    }
}

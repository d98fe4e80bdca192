//! The blob store: photos by content hash, and what the service derives from them
//! (thumbnails, features files, drawn pictures), named by what they are, never by where they
//! lie. `BlobStore` is the seam its backends implement: `LocalFolder`, under the data
//! directory, the default, and `Bucket`, an S3-compatible bucket that many machines share.
//!
//! An upload is put from a stream in two steps, because its name is its hash: `begin` spools
//! it on this machine while hashing (`TempBlob`), `persist` moves the finished spool
//! (`WrittenBlob`) into the store. A blob is read back as a stream (`read`, for the API) or
//! as a file on this machine (`local_file`, for the decoders, which read files).

mod bucket;
mod local;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

use async_trait::async_trait;
use futures_util::stream::BoxStream;
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use tokio::sync::{OwnedRwLockReadGuard, OwnedRwLockWriteGuard};
use tokio_util::bytes::Bytes;

pub use bucket::{Bucket, BucketUrl};
pub use local::LocalFolder;

/// The blob store `url` names: `s3://bucket/prefix?endpoint=…&region=…` (a shared bucket, with
/// this machine's spools and photo cache under `data_dir`), `file://<folder>`, or, with no
/// URL, the local folder under `data_dir`.
pub async fn open(
    url: Option<&str>,
    data_dir: &Path,
    cache_bytes: u64,
) -> std::io::Result<std::sync::Arc<dyn BlobStore>> {
    Ok(match url {
        None => std::sync::Arc::new(LocalFolder::open(data_dir).await?),
        Some(url) if url.starts_with("s3://") => {
            std::sync::Arc::new(Bucket::open(url, data_dir, cache_bytes).await?)
        }
        Some(url) => match url.strip_prefix("file://") {
            Some(folder) if !folder.is_empty() => {
                std::sync::Arc::new(LocalFolder::open(Path::new(folder)).await?)
            }
            _ => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!("blobs.url `{url}` is neither s3://bucket/prefix nor file://<folder>"),
                ))
            }
        },
    })
}

/// What the blob store keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blob<'a> {
    /// An uploaded photo's bytes, by their SHA-256 (hex).
    Photo(&'a str),
    /// The photo's upright JPEG thumbnail, by the photo's SHA-256.
    Thumbnail(&'a str),
    /// A photo's keypoints and descriptors, written once by the index task.
    Features(i64),
    /// A drawn picture in the picture cache, named by the hash of everything drawn in it.
    Picture { key: &'a str, extension: &'a str },
    /// A resumable (tus) upload's bytes so far, by the upload's id (32 hex digits).
    Upload(&'a str),
}

/// A stored blob's bytes, as a stream of chunks.
pub struct Reading {
    pub len: u64,
    pub chunks: BoxStream<'static, std::io::Result<Bytes>>,
}

impl Reading {
    /// All the bytes, for the blobs that are read whole (features files).
    pub async fn bytes(mut self) -> std::io::Result<Vec<u8>> {
        use futures_util::StreamExt;
        let mut out = Vec::with_capacity(self.len as usize);
        while let Some(chunk) = self.chunks.next().await {
            out.extend_from_slice(&chunk?);
        }
        Ok(out)
    }
}

/// A blob as a file on this machine, for as long as the handle lives. From the local folder
/// it is the stored file itself; a remote store would download it into a cache.
#[derive(Debug, Clone)]
pub struct LocalFile {
    path: PathBuf,
}

impl LocalFile {
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A file that is not in any store, for unit tests of what reads photos.
    #[cfg(test)]
    pub(crate) fn at(path: PathBuf) -> LocalFile {
        LocalFile { path }
    }
}

/// What a sweep removed.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SweepReport {
    pub orphan_blobs: usize,
    pub temp_files: usize,
}

#[async_trait]
pub trait BlobStore: Send + Sync + 'static {
    /// Starts spooling an upload.
    async fn begin(&self) -> std::io::Result<TempBlob>;
    /// Moves a spooled upload into the store as `Blob::Photo(its hash)` (a no-op, the spool
    /// removed, when the same bytes are there already).
    async fn persist(&self, blob: &WrittenBlob) -> std::io::Result<()>;
    /// Stores `bytes` as `blob`, atomically: a reader sees the old bytes or the new ones.
    async fn put(&self, blob: Blob<'_>, bytes: Vec<u8>) -> std::io::Result<()>;
    /// The blob's bytes, or None when it is not stored.
    async fn read(&self, blob: Blob<'_>) -> std::io::Result<Option<Reading>>;
    /// The blob as a file on this machine (NotFound when it is not stored).
    async fn local_file(&self, blob: Blob<'_>) -> std::io::Result<LocalFile>;
    async fn exists(&self, blob: Blob<'_>) -> std::io::Result<bool>;
    /// Removes the blob; removing one that is not there is no error.
    async fn remove(&self, blob: Blob<'_>) -> std::io::Result<()>;

    /// Uploads hold it shared from `persist` to the commit of their rows; the sweeper holds it
    /// alone, so it never removes a photo whose row is about to be committed.
    async fn upload_guard(&self) -> OwnedRwLockReadGuard<()>;
    async fn gc_guard(&self) -> OwnedRwLockWriteGuard<()>;
    /// Removes photos no row refers to (with their thumbnails) and stale spools, all older
    /// than `grace`. The caller holds the gc guard.
    async fn sweep(
        &self,
        referenced: &HashSet<String>,
        grace: Duration,
    ) -> std::io::Result<SweepReport>;
    /// Removes the features of photos that no longer exist.
    async fn sweep_features(&self, existing: &HashSet<i64>) -> std::io::Result<usize>;
    /// Keeps the picture cache under `max_bytes`, the least recently written first out.
    async fn trim_pictures(&self, max_bytes: u64) -> std::io::Result<usize>;
    /// Bytes free where uploads are spooled.
    fn spool_free_bytes(&self) -> std::io::Result<u64>;
    /// Whether other machines keep blobs here too (a photo not yet committed may be theirs).
    fn shared(&self) -> bool {
        false
    }

    /// A resumable upload, opened to add bytes at `offset`, which must be how many it holds
    /// (`InvalidInput` otherwise); created at offset 0.
    async fn extend_upload(&self, id: &str, offset: u64) -> std::io::Result<UploadFile>;
    /// How many bytes a resumable upload holds; None when it has none stored.
    async fn upload_len(&self, id: &str) -> std::io::Result<Option<u64>>;
    /// A complete resumable upload moved out as a spool and hashed: what the upload checks
    /// take, as they take a multipart upload's file.
    async fn complete_upload(&self, id: &str) -> std::io::Result<WrittenBlob>;
    /// Removes the resumable uploads whose id is not in `existing`.
    async fn sweep_uploads(&self, existing: &HashSet<String>) -> std::io::Result<usize>;
}

/// A resumable upload open for its next bytes. What was written stays, even if the request
/// that writes it is cut off: the client resumes from there.
pub struct UploadFile {
    file: tokio::fs::File,
    /// The bytes it holds now.
    pub len: u64,
}

impl UploadFile {
    pub async fn write(&mut self, chunk: &[u8]) -> std::io::Result<()> {
        self.file.write_all(chunk).await?;
        self.len += chunk.len() as u64;
        Ok(())
    }

    /// Cuts it back to `len` bytes: a chunk refused after it was written (its checksum, its
    /// length) leaves nothing behind.
    pub async fn truncate(&mut self, len: u64) -> std::io::Result<()> {
        self.file.flush().await?;
        self.file.set_len(len).await?;
        self.len = len;
        Ok(())
    }

    /// Flushes and fsyncs what was written.
    pub async fn sync(&mut self) -> std::io::Result<()> {
        self.file.flush().await?;
        self.file.sync_all().await
    }
}

/// A spooled file hashed whole: `WrittenBlob` for bytes that arrived in pieces.
async fn written_from(spool: PathBuf) -> std::io::Result<WrittenBlob> {
    use tokio::io::AsyncReadExt;
    let mut file = tokio::fs::File::open(&spool).await?;
    let mut hasher = Sha256::new();
    let mut head = Vec::with_capacity(HEAD_LEN);
    let mut size = 0u64;
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf).await?;
        if n == 0 {
            break;
        }
        if head.len() < HEAD_LEN {
            let take = (HEAD_LEN - head.len()).min(n);
            head.extend_from_slice(&buf[..take]);
        }
        hasher.update(&buf[..n]);
        size += n as u64;
    }
    Ok(WrittenBlob {
        spool,
        sha256: hex::encode(hasher.finalize()),
        size,
        head,
    })
}

/// An upload being spooled: a temp file and the running hash. Dropped unfinished (a request
/// cut short), its spool is removed.
pub struct TempBlob {
    path: PathBuf,
    file: tokio::fs::File,
    hasher: Sha256,
    pub size: u64,
    head: Vec<u8>,
}

/// A fully written, fsynced upload, not yet in the store. Its spool is removed when it is
/// dropped, whether `persist` moved it into the store or the upload was refused.
#[derive(Debug)]
pub struct WrittenBlob {
    /// The spool file on this machine (what the upload checks decode).
    pub spool: PathBuf,
    pub sha256: String,
    pub size: u64,
    /// The first bytes, for sniffing the type.
    pub head: Vec<u8>,
}

const HEAD_LEN: usize = 64;

impl TempBlob {
    async fn create(path: PathBuf) -> std::io::Result<TempBlob> {
        let file = tokio::fs::File::create(&path).await?;
        Ok(TempBlob {
            path,
            file,
            hasher: Sha256::new(),
            size: 0,
            head: Vec::with_capacity(HEAD_LEN),
        })
    }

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
            spool: std::mem::take(&mut self.path),
            sha256: hex::encode(std::mem::take(&mut self.hasher).finalize()),
            size: self.size,
            head: std::mem::take(&mut self.head),
        })
    }
}

impl Drop for TempBlob {
    fn drop(&mut self) {
        if !self.path.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

impl Drop for WrittenBlob {
    fn drop(&mut self) {
        // After `persist` the spool was renamed away and this finds nothing.
        let _ = std::fs::remove_file(&self.spool);
    }
}

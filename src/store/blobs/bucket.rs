//! An S3-compatible bucket, shared by every machine that runs the service
//! (`blobs.url = s3://bucket/prefix?endpoint=…&region=…`, credentials from the usual AWS
//! variables): under the prefix, `photos/ab/cd/<hash>`, `thumbnails/ab/<hash>.jpg`,
//! `features/<image id>.feat` and `renders/ab/<key>.<ext>`. What is one machine's alone stays
//! in a local folder under its data directory: upload spools, resumable uploads in progress,
//! and `cache/photos`, the photos this machine's decoders read as files. A photo is named by
//! its hash, so a cached one is never stale; it is checked against the hash as it is fetched,
//! and each sweep trims the cache to `blobs.cache_bytes`, the least recently used first (a
//! photo handed to a task in the last minute stays).

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use futures_util::{StreamExt, TryStreamExt};
use object_store::path::Path as Key;
use object_store::{ObjectStore, PutPayload, WriteMultipart};
use tokio::io::AsyncReadExt;
use tokio::sync::{OwnedRwLockReadGuard, OwnedRwLockWriteGuard};

use super::{
    Blob, BlobStore, LocalFile, LocalFolder, Reading, SweepReport, TempBlob, UploadFile,
    WrittenBlob,
};

/// Where a bucket is: parsed from `s3://bucket/prefix?endpoint=…&region=…`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BucketUrl {
    pub bucket: String,
    pub prefix: String,
    pub endpoint: Option<String>,
    pub region: Option<String>,
}

impl BucketUrl {
    pub fn parse(url: &str) -> Result<BucketUrl, String> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| format!("`{url}` is not an s3:// URL"))?;
        let (place, query) = rest.split_once('?').unwrap_or((rest, ""));
        let (bucket, prefix) = place.split_once('/').unwrap_or((place, ""));
        let valid = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '.';
        if bucket.len() < 3 || bucket.len() > 63 || !bucket.chars().all(valid) {
            return Err(format!(
                "`{bucket}` is not a bucket name (3–63 of a-z 0-9 . -)"
            ));
        }
        let mut out = BucketUrl {
            bucket: bucket.to_string(),
            prefix: prefix.trim_matches('/').to_string(),
            endpoint: None,
            region: None,
        };
        for pair in query.split('&').filter(|p| !p.is_empty()) {
            let (name, value) = pair
                .split_once('=')
                .ok_or_else(|| format!("`{pair}` in `{url}` is not name=value"))?;
            match name {
                "endpoint" if value.starts_with("http://") || value.starts_with("https://") => {
                    out.endpoint = Some(value.trim_end_matches('/').to_string())
                }
                "endpoint" => return Err(format!("endpoint `{value}` is not an http(s) URL")),
                "region" => out.region = Some(value.to_string()),
                other => {
                    return Err(format!(
                        "`{other}` in `{url}` is not one of endpoint, region"
                    ))
                }
            }
        }
        Ok(out)
    }
}

#[derive(Clone)]
pub struct Bucket {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    /// This machine's: spools, resumable uploads, the guards.
    local: LocalFolder,
    cache: PathBuf,
    cache_bytes: u64,
}

/// A cached photo handed to a task this recently (`local_file` marks it so) is not trimmed:
/// the task opens it right after.
const IN_USE: Duration = Duration::from_secs(60);

/// An object store's error as the blob store's callers read errors.
fn io(e: object_store::Error) -> std::io::Error {
    match e {
        object_store::Error::NotFound { .. } => {
            std::io::Error::new(std::io::ErrorKind::NotFound, e.to_string())
        }
        other => std::io::Error::other(other.to_string()),
    }
}

fn is_not_found(e: &object_store::Error) -> bool {
    matches!(e, object_store::Error::NotFound { .. })
}

impl Bucket {
    /// The bucket at `url`, with this machine's parts under `data_dir`, its credentials from
    /// the AWS variables. Fails at once when the bucket cannot be listed (wrong endpoint,
    /// credentials or name).
    pub async fn open(url: &str, data_dir: &Path, cache_bytes: u64) -> std::io::Result<Self> {
        Self::open_with_keys(url, data_dir, cache_bytes, None).await
    }

    /// `open` with this access key id and secret instead of the environment's.
    pub async fn open_with_keys(
        url: &str,
        data_dir: &Path,
        cache_bytes: u64,
        keys: Option<(&str, &str)>,
    ) -> std::io::Result<Self> {
        let at = BucketUrl::parse(url)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
        let mut builder =
            object_store::aws::AmazonS3Builder::from_env().with_bucket_name(&at.bucket);
        if let Some((id, secret)) = keys {
            builder = builder
                .with_access_key_id(id)
                .with_secret_access_key(secret);
        }
        if let Some(endpoint) = &at.endpoint {
            builder = builder
                .with_endpoint(endpoint)
                .with_allow_http(endpoint.starts_with("http://"));
        }
        if let Some(region) = &at.region {
            builder = builder.with_region(region);
        }
        let store = builder.build().map_err(io)?;
        let bucket = Bucket {
            store: Arc::new(store),
            prefix: at.prefix,
            local: LocalFolder::open(data_dir).await?,
            cache: data_dir.join("cache").join("photos"),
            cache_bytes,
        };
        tokio::fs::create_dir_all(&bucket.cache).await?;
        let probe = bucket.key("photos");
        bucket
            .store
            .list_with_delimiter(Some(&probe))
            .await
            .map_err(|e| std::io::Error::other(format!("bucket {url}: {e}")))?;
        Ok(bucket)
    }

    fn key(&self, name: &str) -> Key {
        if self.prefix.is_empty() {
            Key::from(name)
        } else {
            Key::from(format!("{}/{name}", self.prefix))
        }
    }

    /// Where `blob` lies in the bucket (resumable uploads are not in it).
    fn place(&self, blob: Blob<'_>) -> Key {
        self.key(&match blob {
            Blob::Photo(sha256) => format!("photos/{}/{}/{sha256}", &sha256[..2], &sha256[2..4]),
            Blob::Thumbnail(sha256) => format!("thumbnails/{}/{sha256}.jpg", &sha256[..2]),
            Blob::Features(image_id) => format!("features/{image_id}.feat"),
            Blob::Picture { key, extension } => format!("renders/{}/{key}.{extension}", &key[..2]),
            Blob::Upload(id) => format!("uploads/{id}"),
        })
    }

    fn cached(&self, sha256: &str) -> PathBuf {
        self.cache.join(&sha256[..2]).join(sha256)
    }

    /// Every object under `dir` of the prefix.
    async fn list(&self, dir: &str) -> std::io::Result<Vec<object_store::ObjectMeta>> {
        self.store
            .list(Some(&self.key(dir)))
            .map_err(io)
            .try_collect()
            .await
    }

    /// Downloads a photo into the cache, checking it against its hash on the way. It is
    /// spooled as an upload is (the local folder's temp files, which a sweep spares for the
    /// grace), so a download in progress is never swept and one cut off is.
    async fn fetch(&self, sha256: &str, dest: &Path) -> std::io::Result<()> {
        let got = self
            .store
            .get(&self.place(Blob::Photo(sha256)))
            .await
            .map_err(io)?;
        if let Some(dir) = dest.parent() {
            tokio::fs::create_dir_all(dir).await?;
        }
        let mut spool = self.local.begin().await?;
        let mut chunks = got.into_stream();
        while let Some(chunk) = chunks.next().await {
            spool.write(&chunk.map_err(io)?).await?;
        }
        let written = spool.finish().await?;
        if written.sha256 != sha256 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("photo {sha256} in the bucket does not hash to its name"),
            ));
        }
        tokio::fs::rename(&written.spool, dest).await
    }

    /// Whether an object is at `key`.
    async fn has(&self, key: &Key) -> std::io::Result<bool> {
        match self.store.head(key).await {
            Ok(_) => Ok(true),
            Err(e) if is_not_found(&e) => Ok(false),
            Err(e) => Err(io(e)),
        }
    }

    /// Deletes the object at `key`; one that is not there is no error.
    async fn delete(&self, key: &Key) -> std::io::Result<()> {
        match self.store.delete(key).await {
            Err(e) if !is_not_found(&e) => Err(io(e)),
            _ => Ok(()),
        }
    }
}

#[async_trait]
impl BlobStore for Bucket {
    async fn begin(&self) -> std::io::Result<TempBlob> {
        self.local.begin().await
    }

    /// Uploads the spool (in parts, as it is read), then keeps it in the cache: the tasks
    /// that read the photo next most likely run here.
    async fn persist(&self, blob: &WrittenBlob) -> std::io::Result<()> {
        let key = self.place(Blob::Photo(&blob.sha256));
        if self.has(&key).await? {
            return Ok(());
        }
        let upload = self.store.put_multipart(&key).await.map_err(io)?;
        let mut writer = WriteMultipart::new(upload);
        let mut file = tokio::fs::File::open(&blob.spool).await?;
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = match file.read(&mut buf).await {
                Ok(n) => n,
                Err(e) => {
                    let _ = writer.abort().await;
                    return Err(e);
                }
            };
            if n == 0 {
                break;
            }
            writer.wait_for_capacity(4).await.map_err(io)?;
            writer.write(&buf[..n]);
        }
        writer.finish().await.map_err(io)?;
        let cached = self.cached(&blob.sha256);
        if let Some(dir) = cached.parent() {
            tokio::fs::create_dir_all(dir).await?;
        }
        // The spool is on this machine's disk, as the cache is: a rename, or nothing lost.
        let _ = tokio::fs::rename(&blob.spool, &cached).await;
        Ok(())
    }

    async fn put(&self, blob: Blob<'_>, bytes: Vec<u8>) -> std::io::Result<()> {
        self.store
            .put(&self.place(blob), PutPayload::from(bytes))
            .await
            .map(|_| ())
            .map_err(io)
    }

    async fn read(&self, blob: Blob<'_>) -> std::io::Result<Option<Reading>> {
        match self.store.get(&self.place(blob)).await {
            Ok(got) => Ok(Some(Reading {
                len: got.meta.size,
                chunks: got.into_stream().map_err(io).boxed(),
            })),
            Err(e) if is_not_found(&e) => Ok(None),
            Err(e) => Err(io(e)),
        }
    }

    async fn local_file(&self, blob: Blob<'_>) -> std::io::Result<LocalFile> {
        let Blob::Photo(sha256) = blob else {
            return Err(std::io::Error::new(
                std::io::ErrorKind::Unsupported,
                format!("{blob:?} is not read as a file"),
            ));
        };
        let path = self.cached(sha256);
        if tokio::fs::try_exists(&path).await? {
            // Marked as just used: the cache is trimmed least recently used first, and one
            // in use is spared.
            let _ = std::fs::File::options()
                .write(true)
                .open(&path)
                .and_then(|f| f.set_modified(std::time::SystemTime::now()));
        } else {
            self.fetch(sha256, &path).await?;
        }
        Ok(LocalFile { path })
    }

    async fn exists(&self, blob: Blob<'_>) -> std::io::Result<bool> {
        if let Blob::Upload(_) = blob {
            return self.local.exists(blob).await;
        }
        self.has(&self.place(blob)).await
    }

    async fn remove(&self, blob: Blob<'_>) -> std::io::Result<()> {
        match blob {
            Blob::Upload(_) => return self.local.remove(blob).await,
            Blob::Photo(sha256) => match tokio::fs::remove_file(self.cached(sha256)).await {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => {}
            },
            _ => {}
        }
        self.delete(&self.place(blob)).await
    }

    async fn upload_guard(&self) -> OwnedRwLockReadGuard<()> {
        self.local.upload_guard().await
    }

    async fn gc_guard(&self) -> OwnedRwLockWriteGuard<()> {
        self.local.gc_guard().await
    }

    /// Photos and thumbnails no row names, older than `grace` in the bucket (another machine
    /// may have stored a photo whose rows it has yet to commit: the grace covers it), the
    /// cached copies of photos no row names, and this machine's stale spools.
    async fn sweep(
        &self,
        referenced: &HashSet<String>,
        grace: Duration,
    ) -> std::io::Result<SweepReport> {
        let cutoff =
            chrono::Utc::now() - chrono::Duration::from_std(grace).unwrap_or(chrono::Duration::MAX);
        let mut report = self.local.sweep(referenced, grace).await?;
        for (dir, strip) in [("photos", ""), ("thumbnails", ".jpg")] {
            for meta in self.list(dir).await? {
                let name = meta.location.filename().unwrap_or_default();
                let sha = name.strip_suffix(strip).unwrap_or(name);
                if !referenced.contains(sha) && meta.last_modified <= cutoff {
                    self.delete(&meta.location).await?;
                    if dir == "photos" {
                        report.orphan_blobs += 1;
                    }
                }
            }
        }
        // The photo cache: copies no row names go, and what is left is trimmed to its size
        // here, off the path that fetches photos.
        let (cache, max) = (self.cache.clone(), self.cache_bytes);
        let referenced = referenced.clone();
        tokio::task::spawn_blocking(move || {
            for path in super::local::walk_files(&cache)? {
                let name = path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .unwrap_or_default();
                if !referenced.contains(name) {
                    let _ = std::fs::remove_file(&path);
                }
            }
            let in_use = std::time::SystemTime::now().checked_sub(IN_USE);
            super::local::trim_folder(&cache, max, in_use).map(|_| ())
        })
        .await
        .map_err(std::io::Error::other)??;
        Ok(report)
    }

    async fn sweep_features(&self, existing: &HashSet<i64>) -> std::io::Result<usize> {
        let mut removed = 0;
        for meta in self.list("features").await? {
            let id = meta
                .location
                .filename()
                .and_then(|n| n.strip_suffix(".feat"))
                .and_then(|s| s.parse::<i64>().ok());
            if id.is_none_or(|id| !existing.contains(&id)) {
                self.delete(&meta.location).await?;
                removed += 1;
            }
        }
        Ok(removed)
    }

    /// Keeps the pictures in the bucket under `max_bytes`, the least recently written first
    /// out.
    async fn trim_pictures(&self, max_bytes: u64) -> std::io::Result<usize> {
        let mut pictures = self.list("renders").await?;
        let mut total: u64 = pictures.iter().map(|m| m.size).sum();
        pictures.sort_by_key(|m| m.last_modified);
        let mut removed = 0;
        for meta in pictures {
            if total <= max_bytes {
                break;
            }
            self.delete(&meta.location).await?;
            total = total.saturating_sub(meta.size);
            removed += 1;
        }
        Ok(removed)
    }

    fn spool_free_bytes(&self) -> std::io::Result<u64> {
        self.local.spool_free_bytes()
    }

    fn shared(&self) -> bool {
        true
    }

    async fn extend_upload(&self, id: &str, offset: u64) -> std::io::Result<UploadFile> {
        self.local.extend_upload(id, offset).await
    }

    async fn upload_len(&self, id: &str) -> std::io::Result<Option<u64>> {
        self.local.upload_len(id).await
    }

    async fn complete_upload(&self, id: &str) -> std::io::Result<WrittenBlob> {
        self.local.complete_upload(id).await
    }

    async fn sweep_uploads(&self, existing: &HashSet<String>) -> std::io::Result<usize> {
        self.local.sweep_uploads(existing).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bucket_url_names_bucket_prefix_endpoint_and_region() {
        let at = BucketUrl::parse(
            "s3://inspections/trestle/prod/?endpoint=http://127.0.0.1:9000&region=eu-west-1",
        )
        .unwrap();
        assert_eq!(at.bucket, "inspections");
        assert_eq!(at.prefix, "trestle/prod");
        assert_eq!(at.endpoint.as_deref(), Some("http://127.0.0.1:9000"));
        assert_eq!(at.region.as_deref(), Some("eu-west-1"));
        assert_eq!(BucketUrl::parse("s3://photos").unwrap().prefix, "");
        for bad in [
            "file:///data",
            "s3://",
            "s3://Upper",
            "s3://b?endpoint=ftp://x",
            "s3://bucket?colour=red",
            "s3://bucket?endpoint",
        ] {
            assert!(BucketUrl::parse(bad).is_err(), "{bad}");
        }
    }
}

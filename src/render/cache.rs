//! The picture cache: each picture is drawn once for a given content (its key hashes
//! everything drawn in it), from photos fetched out of the blob store only when it is not
//! cached yet, on the pool of the work a client waits on, within a deadline; then it is kept
//! in the blob store (`Blob::Picture`), the cache held under its budget.

use std::time::Duration;

use opencv::core::Mat;
use sha2::{Digest, Sha256};

use super::{encode, Encoding, RenderError};
use crate::jobs::{App, CpuPool};
use crate::store::blobs::{Blob, LocalFile};

/// A picture's name in the cache: the hash of everything drawn in it.
fn key(parts: &[String]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update(p.as_bytes());
        h.update([0]);
    }
    hex::encode(h.finalize())
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("the picture was not drawn within {0} s")]
    Timeout(u64),
    #[error(transparent)]
    Render(#[from] RenderError),
    #[error("blob store: {0}")]
    Store(#[from] std::io::Error),
    #[error("drawing: {0}")]
    Worker(String),
}

/// Where the picture of `key` is kept.
pub fn blob(key: &str, encoding: Encoding) -> Blob<'_> {
    Blob::Picture {
        key,
        extension: encoding.extension(),
    }
}

/// Makes sure the picture of `parts` (everything drawn in it) is in the cache, drawing it first
/// if needed from `photos` (by content hash), which `draw` gets as files on this machine, in
/// the same order; its key.
pub async fn ensure(
    app: &App,
    pool: &CpuPool,
    parts: &[String],
    encoding: Encoding,
    photos: Vec<String>,
    draw: impl FnOnce(Vec<LocalFile>) -> Result<Mat, RenderError> + Send + 'static,
) -> Result<String, CacheError> {
    let blobs = app.blobs.as_ref();
    let key = key(parts);
    let cached = blob(&key, encoding);
    if blobs.exists(cached).await.unwrap_or(false) {
        return Ok(key);
    }
    let mut files = Vec::with_capacity(photos.len());
    for sha256 in &photos {
        files.push(blobs.local_file(Blob::Photo(sha256)).await?);
    }
    let limits = &app.config.limits;
    let deadline = Duration::from_secs(limits.render_timeout_secs);
    let job = pool.run(move || encode(&draw(files)?, encoding));
    let bytes = match tokio::time::timeout(deadline, job).await {
        Err(_) => return Err(CacheError::Timeout(limits.render_timeout_secs)),
        Ok(joined) => joined.map_err(|e| CacheError::Worker(e.to_string()))??,
    };
    blobs.put(cached, bytes).await?;
    let budget = limits.render_cache_bytes;
    let cache = app.blobs.clone();
    tokio::spawn(async move {
        if let Err(e) = cache.trim_pictures(budget).await {
            tracing::warn!(error = %e, "trimming the picture cache");
        }
    });
    Ok(key)
}

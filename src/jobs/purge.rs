//! `purge`: after an image, survey or asset is deleted, removes the blobs and thumbnails that
//! no remaining image refers to.

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

use super::{TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::blobs::Blob;
use crate::store::images;
use crate::store::tasks::Task;

#[derive(Debug, Serialize, Deserialize)]
pub struct PurgePayload {
    pub sha256: Vec<String>,
}

pub struct Purge;

#[async_trait]
impl TaskHandler for Purge {
    fn kind(&self) -> TaskKind {
        TaskKind::Purge
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let payload: PurgePayload = serde_json::from_str(&task.payload)
            .map_err(|e| TaskError::Input(format!("bad payload: {e}")))?;
        let blobs = &ctx.queue.blobs;
        let _gc = blobs.gc_guard().await;
        for sha in &payload.sha256 {
            if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(TaskError::Input(format!("not a content hash: {sha}")));
            }
            if !images::hash_is_referenced(&ctx.queue.db, sha).await? {
                for blob in [Blob::Photo(sha), Blob::Thumbnail(sha)] {
                    blobs
                        .remove(blob)
                        .await
                        .map_err(|e| TaskError::Transient(format!("removing blob {sha}: {e}")))?;
                }
            }
        }
        let existing = images::all_ids(&ctx.queue.db).await?;
        blobs
            .sweep_features(&existing)
            .await
            .map_err(|e| TaskError::Transient(format!("removing features: {e}")))?;
        let mut tx = ctx.begin().await?;
        // The asset's chains lose the deleted photos' detections, and its plan their pairs.
        if let Some(asset_id) = task.asset_id {
            if crate::store::assets::get(&mut tx, asset_id)
                .await?
                .is_some()
            {
                super::after_matches(&mut tx, &ctx.queue, asset_id).await?;
            }
        }
        ctx.succeed(tx, task).await
    }
}

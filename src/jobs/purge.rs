//! Deleting an image, a survey or an asset (`delete`), and the `purge` task it queues, which
//! removes the blobs and thumbnails that no remaining image refers to.

use async_trait::async_trait;
use serde::{Deserialize, Serialize};

use super::{App, TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::blobs::Blob;
use crate::store::tasks::{self, Owner, Task};
use crate::store::{assets, images, surveys, StoreError};

#[derive(Debug, Serialize, Deserialize)]
pub struct PurgePayload {
    pub sha256: Vec<String>,
}

/// Deletes what `owner` names, with everything under it, in one unit of work: its unfinished
/// tasks are cancelled and a `purge` task queued for its files. The purge task, or `None`
/// where nothing of that id exists.
pub async fn delete(app: &App, owner: Owner) -> Result<Option<Task>, StoreError> {
    let mut tx = app.db.write().await?;
    tasks::cancel_owned(&mut tx, owner).await?;
    let deleted = match owner {
        Owner::Asset(id) => assets::delete(&mut tx, id)
            .await?
            .map(|hashes| (Some(id), hashes)),
        Owner::Survey(id) => match surveys::get(&mut tx, id).await? {
            Some(survey) => surveys::delete(&mut tx, id)
                .await?
                .map(|hashes| (Some(survey.asset_id), hashes)),
            None => None,
        },
        Owner::Image(id) => match images::get(&mut tx, id).await? {
            Some(image) => images::delete(&mut tx, id)
                .await?
                .map(|sha| (Some(image.asset_id), vec![sha])),
            None => None,
        },
    };
    let Some((asset_id, sha256)) = deleted else {
        return Ok(None);
    };
    let mut new = app.new_task(TaskKind::Purge);
    new.asset_id = asset_id;
    new.payload = serde_json::to_value(PurgePayload { sha256 })
        .map_err(|e| StoreError::Other(format!("purge payload: {e}")))?;
    let task = tasks::enqueue(&mut tx, &new).await?;
    tx.commit().await?;
    app.wake_workers();
    Ok(Some(task))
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
        let blobs = &ctx.app.blobs;
        let _gc = blobs.gc_guard().await;
        for sha in &payload.sha256 {
            if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(TaskError::Input(format!("not a content hash: {sha}")));
            }
            if !images::hash_is_referenced(&ctx.app.db, sha).await? {
                for blob in [Blob::Photo(sha), Blob::Thumbnail(sha)] {
                    blobs
                        .remove(blob)
                        .await
                        .map_err(|e| TaskError::Transient(format!("removing blob {sha}: {e}")))?;
                }
            }
        }
        let existing = images::all_ids(&ctx.app.db).await?;
        blobs
            .sweep_features(&existing)
            .await
            .map_err(|e| TaskError::Transient(format!("removing features: {e}")))?;
        let mut tx = ctx.begin().await?;
        // The asset's chains lose the deleted photos' detections, and its plan their pairs.
        if let Some(asset_id) = task.asset_id {
            if assets::get(&mut tx, asset_id).await?.is_some() {
                super::after_matches(&mut tx, &ctx.app, asset_id).await?;
            }
        }
        ctx.succeed(tx, task).await
    }
}

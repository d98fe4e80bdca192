//! `index`: RootSIFT features of a photo, rulers masked out, stored once; then its matching.

use async_trait::async_trait;

use super::{regions, TaskContext, TaskError, TaskHandler, INDEX, MASKED_OUT, MATCH};
use crate::store::detections;
use crate::store::images::{self, Stage};
use crate::store::tasks::{self, Task};
use crate::vision::features::{extract, Settings};

pub struct Index;

#[async_trait]
impl TaskHandler for Index {
    fn kind(&self) -> &'static str {
        INDEX
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let queue = &ctx.queue;
        let image_id = task
            .image_id
            .ok_or_else(|| TaskError::Input("index task without an image".into()))?;
        let Some(image) = images::get(&queue.pool, image_id).await? else {
            let tx = ctx.begin().await?;
            return ctx.succeed(tx, task).await;
        };
        let cfg = queue.config.matching.clone();
        let dets = detections::for_image(&queue.pool, image_id).await?;
        let utilities: Vec<_> = dets
            .into_iter()
            .filter(|d| MASKED_OUT.contains(&d.class.as_str()))
            .collect();
        let path = queue.blobs.path(&image.sha256);
        let features = queue
            .cpu
            .run(move || {
                let masked = regions(&utilities, cfg.utility_dilate_px);
                let settings = Settings {
                    max_side: cfg.max_side,
                    max_features: cfg.max_features,
                };
                extract(&path, settings, |x, y| {
                    !masked
                        .iter()
                        .any(|r| r.dilated.contains(f64::from(x), f64::from(y)))
                })
            })
            .await
            .map_err(|e| TaskError::Transient(format!("index worker: {e}")))?
            .map_err(|e| TaskError::Input(format!("features: {e}")))?;
        queue
            .blobs
            .write_features(image_id, features.encode())
            .await
            .map_err(|e| TaskError::Transient(format!("writing features: {e}")))?;
        let mut tx = ctx.begin().await?;
        images::set_stage(&mut tx, image_id, Stage::Indexed).await?;
        let mut next = queue.new_task(MATCH);
        next.priority = 5;
        next.asset_id = Some(image.asset_id);
        next.survey_id = Some(image.survey_id);
        next.image_id = Some(image_id);
        tasks::enqueue(&mut tx, &next).await?;
        ctx.succeed(tx, task).await
    }
}

//! `detect`: the detection models on one photo of a `detection: model` survey. Its model
//! detections are replaced as a whole (a retry or a replay stores the same), then the photo is
//! indexed (rulers masked out) and matched.

use async_trait::async_trait;

use super::{TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::detections::{self, NewDetection};
use crate::store::images::{self, Stage};
use crate::store::tasks::{self, Task};
use trestle_vision::detect::{DetectError, Tiling};

pub struct Detect;

#[async_trait]
impl TaskHandler for Detect {
    fn kind(&self) -> TaskKind {
        TaskKind::Detect
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let app = &ctx.app;
        let image_id = task
            .image_id
            .ok_or_else(|| TaskError::Input("detect task without an image".into()))?;
        let Some(image) = images::get(&app.db, image_id).await? else {
            let tx = ctx.begin().await?;
            return ctx.succeed(tx, task).await;
        };
        let photo = app.photo_file(&image.sha256).await?;
        let segmenters = app.segmenters.clone();
        let tiling = Tiling {
            tile: app.config.detection.tile,
            overlap: app.config.detection.overlap,
            full_resolution: app.config.detection.full_resolution,
        };
        let found = app
            .cpu
            .run(move || -> Result<Vec<NewDetection>, DetectError> {
                let bgr = trestle_vision::detect::read_upright(photo.path())?;
                let mut all = Vec::new();
                for s in &segmenters {
                    let (size, found) = s.detect_image(&bgr, tiling)?;
                    all.push((s, size, found));
                }
                // A ruler whose ticks can be read gives every detection of the photo its size.
                let rulers: Vec<_> = all
                    .iter()
                    .flat_map(|(_, _, found)| found.iter())
                    .filter(|f| super::MASKED_OUT.contains(&f.class.as_str()))
                    .collect();
                let mm_per_px = trestle_vision::scale::read(&bgr, &rulers)?;
                let mut out = Vec::new();
                for (s, (w, h), found) in all {
                    for f in found {
                        out.push(NewDetection {
                            class: f.class,
                            score: Some(f.score),
                            bbox: f.bbox,
                            area: f.area,
                            length_px: f.length_px,
                            rle: f.rle,
                            mask_width: w,
                            mask_height: h,
                            external_id: None,
                            model: Some(format!("{}@{}", s.name, s.version)),
                            width_px: Some(f.width_px),
                            polygons: Some(
                                serde_json::to_string(&f.polygons).expect("numbers serialise"),
                            ),
                            mm_per_px,
                            crowd: false,
                        });
                    }
                }
                Ok(out)
            })
            .await
            .map_err(|e| TaskError::Transient(format!("detect worker: {e}")))?
            .map_err(|e| match e {
                DetectError::Unreadable => TaskError::Input(e.to_string()),
                other => TaskError::Transient(other.to_string()),
            })?;
        let mut tx = ctx.begin().await?;
        detections::replace(&mut tx, image.id, image.asset_id, "model", &found).await?;
        images::set_stage(&mut tx, image.id, Stage::Detected).await?;
        let mut next = app.new_task(TaskKind::Index);
        next.asset_id = Some(image.asset_id);
        next.survey_id = Some(image.survey_id);
        next.image_id = Some(image.id);
        tasks::enqueue(&mut tx, &next).await?;
        ctx.succeed(tx, task).await
    }
}

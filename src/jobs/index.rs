//! `index`: RootSIFT features of a photo, rulers masked out, its bag of visual words and its
//! CNN descriptor (rulers painted out), stored once; then its matching.

use async_trait::async_trait;

use super::{covered, regions, TaskContext, TaskError, TaskHandler, TaskKind, MASKED_OUT};
use crate::overlaps::bow::Bag;
use crate::overlaps::vocabulary::Vocabulary;
use crate::store::blobs::Blob;
use crate::store::images::{self, Stage};
use crate::store::tasks::{self, Task};
use crate::store::{detections, matches};
use trestle_vision::features::{extract, FeatureError};

pub struct Index;

#[async_trait]
impl TaskHandler for Index {
    fn kind(&self) -> TaskKind {
        TaskKind::Index
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let app = &ctx.app;
        let image_id = task
            .image_id
            .ok_or_else(|| TaskError::Input("index task without an image".into()))?;
        let Some(image) = images::get(&app.db, image_id).await? else {
            let tx = ctx.begin().await?;
            return ctx.succeed(tx, task).await;
        };
        let cfg = app.config.matching.clone();
        let dets = detections::for_image(&app.db, image_id).await?;
        let utilities: Vec<_> = dets
            .into_iter()
            .filter(|d| MASKED_OUT.contains(&d.class.as_str()))
            .collect();
        let key = utility_key(&utilities);
        let descriptor = app.descriptor.clone();
        let fresh = matches::utility_key(&app.db, image_id).await?.as_deref() == Some(key.as_str())
            && (descriptor.is_none()
                || matches::has_descriptor(&app.db, image_id, cfg.retrieval.zoom_top_k > 0)
                    .await?)
            && app
                .blobs
                .exists(Blob::Features(image_id))
                .await
                .unwrap_or(false);
        if fresh {
            // Same rulers as last time: the features stand; only the matching is redone.
            let mut tx = ctx.begin().await?;
            enqueue_match(ctx, &mut tx, &image).await?;
            return ctx.succeed(tx, task).await;
        }
        let photo = app.photo_file(&image.sha256).await?;
        let (features, bag, cnn) = app
            .cpu
            .run(move || -> Result<_, String> {
                let masked = regions(&utilities, cfg.features.utility_dilate_px);
                let settings = cfg.features();
                let on_ruler = |x: f32, y: f32| covered(&masked, x, y);
                let failed = |e: FeatureError| format!("features: {e}");
                let features =
                    extract(photo.path(), settings, |x, y| !on_ruler(x, y)).map_err(failed)?;
                let bag = if cfg.retrieval.vocabulary.exists() {
                    let mut vocabulary =
                        Vocabulary::load(&cfg.retrieval.vocabulary).map_err(failed)?;
                    Some(Bag::from_words(
                        &vocabulary.assign(&features).map_err(failed)?,
                    ))
                } else {
                    None
                };
                let cnn = descriptor
                    .map(|d| d.describe(photo.path(), on_ruler, cfg.retrieval.zoom_top_k > 0))
                    .transpose()
                    .map_err(|e| format!("descriptor: {e}"))?;
                Ok((features, bag, cnn))
            })
            .await
            .map_err(|e| TaskError::Transient(format!("index worker: {e}")))?
            .map_err(TaskError::Input)?;
        app.blobs
            .put(Blob::Features(image_id), features.encode())
            .await
            .map_err(|e| TaskError::Transient(format!("writing features: {e}")))?;
        crate::failpoint::hit(crate::failpoint::INDEX_AFTER_FEATURES)
            .map_err(|e| TaskError::Transient(e.to_string()))?;
        let mut tx = ctx.begin().await?;
        let words = bag.map(|b| b.encode());
        let cnn = cnn.map(|d| {
            let regions = (!d.regions.is_empty())
                .then(|| trestle_vision::descriptor::encode_regions(&d.regions));
            (trestle_vision::descriptor::encode(&d.whole), regions)
        });
        matches::set_index(
            &mut tx,
            image_id,
            image.asset_id,
            words.as_deref(),
            cnn.as_ref().map(|(w, r)| (w.as_slice(), r.as_deref())),
            &key,
        )
        .await?;
        images::set_stage(&mut tx, image_id, Stage::Indexed).await?;
        enqueue_match(ctx, &mut tx, &image).await?;
        ctx.succeed(tx, task).await
    }
}

/// Queues the photo's matching, except in a survey whose detections are imported while its
/// photo has none yet: its matching comes with the import, so it is not done twice.
async fn enqueue_match(
    ctx: &TaskContext,
    tx: &mut crate::store::Tx,
    image: &images::Image,
) -> Result<(), TaskError> {
    let survey = crate::store::surveys::get(&mut *tx, image.survey_id).await?;
    if survey.is_some_and(|s| s.detection == "external") && image.detected_at.is_none() {
        return Ok(());
    }
    let mut next = ctx.app.new_task(TaskKind::Match);
    next.asset_id = Some(image.asset_id);
    next.survey_id = Some(image.survey_id);
    next.image_id = Some(image.id);
    tasks::enqueue_once(tx, &next).await?;
    Ok(())
}

/// Identifies the set of ruler masks (ids and masks), so a re-index can tell if they changed.
fn utility_key(utilities: &[crate::store::detections::Detection]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for d in utilities {
        h.update(d.rle.as_bytes());
        h.update(b"|");
    }
    format!("{}:{}", utilities.len(), hex::encode(&h.finalize()[..8]))
}

//! `ingest`: reads EXIF and DJI XMP, decodes the photo and writes its thumbnail.

use std::path::Path;

use async_trait::async_trait;

use super::{stored_file_error, TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::blobs::Blob;
use crate::store::images;
use crate::store::tasks::Task;
use trestle_vision::{decode, exif};

pub const THUMBNAIL_SIDE: u32 = 320;

pub struct Ingest;

#[async_trait]
impl TaskHandler for Ingest {
    fn kind(&self) -> TaskKind {
        TaskKind::Ingest
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let app = &ctx.app;
        let image_id = task
            .image_id
            .ok_or_else(|| TaskError::Input("ingest task without an image".into()))?;
        let Some(image) = images::get(&app.db, image_id).await? else {
            // Deleted since it was queued: nothing left to do.
            let tx = ctx.begin().await?;
            return ctx.succeed(tx, task).await;
        };
        let photo = app.photo_file(&image.sha256).await?;
        let max_pixels = app.config.limits.max_pixels;
        let (meta, thumb) = app
            .cpu
            .run(move || examine(photo.path(), max_pixels, THUMBNAIL_SIDE))
            .await
            .map_err(|e| TaskError::Transient(format!("ingest worker: {e}")))?
            .map_err(|e| match e {
                decode::DecodeError::Io(e) => stored_file_error(e),
                other => TaskError::Input(other.to_string()),
            })?;
        app.blobs
            .put(Blob::Thumbnail(&image.sha256), thumb)
            .await
            .map_err(|e| TaskError::Transient(format!("writing thumbnail: {e}")))?;
        let mut tx = ctx.begin().await?;
        images::set_ingested(&mut tx, image.id, &meta).await?;
        // Photos of a `detection: model` survey are detected first (the index masks rulers).
        let survey = crate::store::surveys::get(&mut tx, image.survey_id).await?;
        let detect = !app.segmenters.is_empty() && survey.is_some_and(|s| s.detection == "model");
        let mut next = app.new_task(if detect {
            TaskKind::Detect
        } else {
            TaskKind::Index
        });
        next.asset_id = Some(image.asset_id);
        next.survey_id = Some(image.survey_id);
        next.image_id = Some(image.id);
        crate::store::tasks::enqueue(&mut tx, &next).await?;
        ctx.succeed(tx, task).await
    }
}

/// Reads the photo's metadata and makes its upright thumbnail.
pub fn examine(
    path: &Path,
    max_pixels: u64,
    side: u32,
) -> Result<(exif::Exif, Vec<u8>), decode::DecodeError> {
    let meta = exif::read(path)?;
    let format = decode::sniff_file(path)?.ok_or(decode::DecodeError::Unsupported)?;
    let picture = decode::decode(path, format, max_pixels)?;
    let thumb = decode::thumbnail(&picture, meta.orientation, side)?;
    Ok((meta, thumb))
}

pub fn make_thumbnail(
    path: &Path,
    max_pixels: u64,
    side: u32,
) -> Result<Vec<u8>, decode::DecodeError> {
    examine(path, max_pixels, side).map(|(_, thumb)| thumb)
}

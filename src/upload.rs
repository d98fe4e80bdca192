//! Accepting uploaded photos: check each written file before any row exists, move the good
//! ones into the blob store, then insert images and their ingest tasks in one transaction.
//! An upload is all-or-nothing: one bad file refuses the whole request and stores nothing.

use crate::jobs::{App, CpuPool, TaskKind};
use crate::store::blobs::WrittenBlob;
use crate::store::images::{self, Image, NewImage};
use crate::store::surveys::Survey;
use crate::store::{tasks, StoreError};
use trestle_vision::decode::{self, DecodeError, Format};

/// One uploaded file, written and hashed, not yet accepted.
pub struct Incoming {
    pub file_name: String,
    pub blob: WrittenBlob,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Created,
    Duplicate,
}

pub struct Accepted {
    pub file_name: String,
    pub outcome: Outcome,
    pub image: Image,
}

#[derive(Debug)]
pub enum Rejection {
    Empty,
    Unsupported,
    NameMismatch(Format),
    TooLarge { width: u32, height: u32, limit: u64 },
    Corrupt(String),
}

#[derive(Debug, thiserror::Error)]
pub enum IntakeError {
    #[error("file {index} ({file_name}) was refused: {reason:?}")]
    Rejected {
        index: usize,
        file_name: String,
        reason: Rejection,
    },
    #[error("the task queue is full")]
    QueueFull,
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The name as uploaded, minus any directories and control characters, at most 255 bytes.
pub fn clean_file_name(raw: Option<&str>) -> String {
    let base = raw
        .unwrap_or_default()
        .rsplit(['/', '\\'])
        .next()
        .unwrap_or_default();
    let mut name: String = base.chars().filter(|c| !c.is_control()).collect();
    name = name.trim().to_string();
    while name.len() > 255 {
        name.pop();
    }
    if name.is_empty() || name == "." || name == ".." {
        "unnamed".into()
    } else {
        name
    }
}

/// The checks every file passes before it is stored: type by magic bytes, the name agrees
/// with it, the header's pixel count is under the cap, and the whole image decodes.
fn check(
    file_name: &str,
    blob: &WrittenBlob,
    max_pixels: u64,
) -> Result<(Format, u32, u32), Rejection> {
    if blob.size == 0 {
        return Err(Rejection::Empty);
    }
    let format = decode::sniff(&blob.head).ok_or(Rejection::Unsupported)?;
    if !decode::extension_agrees(file_name, format) {
        return Err(Rejection::NameMismatch(format));
    }
    let image = decode::decode(&blob.spool, format, max_pixels).map_err(|e| match e {
        DecodeError::TooLarge {
            width,
            height,
            limit,
            ..
        } => Rejection::TooLarge {
            width,
            height,
            limit,
        },
        DecodeError::Unsupported => Rejection::Unsupported,
        other => Rejection::Corrupt(other.to_string()),
    })?;
    Ok((format, image.width(), image.height()))
}

/// Checks and stores an upload's files, all or none. The checks run on `cpu`, the pool of the
/// work a client waits on, not behind the queue's tasks.
pub async fn accept(
    app: &App,
    cpu: &CpuPool,
    survey: &Survey,
    files: Vec<Incoming>,
) -> Result<Vec<Accepted>, IntakeError> {
    let max_pixels = app.config.limits.max_pixels;
    let mut checked = Vec::with_capacity(files.len());
    for (index, file) in files.into_iter().enumerate() {
        let (name, blob) = (file.file_name, file.blob);
        let (verdict, name, blob) = cpu
            .run(move || (check(&name, &blob, max_pixels), name, blob))
            .await
            .map_err(|e| StoreError::Other(format!("upload check: {e}")))?;
        match verdict {
            Ok((format, w, h)) => checked.push((name, blob, format, w, h)),
            Err(reason) => {
                return Err(IntakeError::Rejected {
                    index,
                    file_name: name,
                    reason,
                })
            }
        }
    }
    if !app.has_room().await? {
        return Err(IntakeError::QueueFull);
    }

    let _uploading = app.blobs.upload_guard().await;
    for (_, blob, ..) in &checked {
        app.blobs.persist(blob).await.map_err(StoreError::from)?;
    }
    crate::failpoint::hit(crate::failpoint::BLOB_AFTER_RENAME)
        .map_err(|e| StoreError::from(std::io::Error::from(e)))?;
    let mut tx = app.db.write().await?;
    let mut accepted = Vec::with_capacity(checked.len());
    for (file_name, blob, format, width, height) in checked {
        if let Some(image) = images::find_by_hash(&mut tx, survey.asset_id, &blob.sha256).await? {
            accepted.push(Accepted {
                file_name,
                outcome: Outcome::Duplicate,
                image,
            });
            continue;
        }
        let image = images::insert(
            &mut tx,
            &NewImage {
                asset_id: survey.asset_id,
                survey_id: survey.id,
                sha256: &blob.sha256,
                file_name: &file_name,
                content_type: format.mime(),
                byte_size: blob.size as i64,
                width: i64::from(width),
                height: i64::from(height),
            },
        )
        .await?;
        let mut task = app.new_task(TaskKind::Ingest);
        task.asset_id = Some(image.asset_id);
        task.survey_id = Some(image.survey_id);
        task.image_id = Some(image.id);
        tasks::enqueue(&mut tx, &task).await?;
        accepted.push(Accepted {
            file_name,
            outcome: Outcome::Created,
            image,
        });
    }
    tx.commit().await?;
    drop(_uploading);
    app.wake_workers();
    Ok(accepted)
}

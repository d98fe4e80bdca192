//! Detections imported from a labelling tool, for surveys with `detection: external`: a COCO
//! file onto the survey's photos (matched by file name: the exact name, else the base name
//! where exactly one photo has it), or one photo's annotations. Every mask is checked against
//! its photo's (EXIF-oriented) size. Each updated photo's imported detections are replaced and
//! it is re-indexed (then matched and chained), all of one import in one unit of work: a
//! refusal stores nothing.

use std::collections::HashMap;

use serde::Deserialize;
use utoipa::ToSchema;

use crate::jobs::{App, TaskKind};
use crate::store::detections::{self, NewDetection};
use crate::store::images::{self, Image};
use crate::store::surveys::Survey;
use crate::store::tasks::{self, Task};
use crate::store::{StoreError, Tx};
use trestle_core::coco::{CocoFile, Mask, Segmentation};

/// Why an import was refused; nothing of it was stored.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error("{0}")]
    InvalidParameter(String),
    /// A mask, or a photo's size, that does not fit.
    #[error("{0}")]
    InvalidMask(String),
    /// The survey's detections come from the models.
    #[error("{0}")]
    NotExternal(String),
    #[error(transparent)]
    Store(#[from] StoreError),
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ImportedAnnotation {
    /// Kept as the detection's `external_id`.
    pub id: Option<i64>,
    /// `crack`, `corrosion`, `ruler`, …
    pub category: String,
    pub segmentation: Segmentation,
    pub score: Option<f64>,
    /// COCO's crowd flag, 0 or 1: kept, and given back by the export.
    #[serde(default)]
    pub iscrowd: u8,
}

/// What an import of a COCO file did.
pub struct Imported {
    /// The re-index task of each updated photo.
    pub tasks: Vec<Task>,
    pub detections: usize,
    pub unmatched_file_names: Vec<String>,
    pub ambiguous_file_names: Vec<String>,
}

/// Imports a COCO file's annotations onto the survey's photos.
pub async fn into_survey(
    app: &App,
    survey: &Survey,
    coco: &CocoFile,
) -> Result<Imported, ImportError> {
    external_only(survey)?;
    let survey_photos = images::for_survey(&app.db, survey.id).await?;
    // Uploaded names are base names already (`clean_file_name`); two photos may share one.
    let mut by_name: HashMap<&str, Vec<&Image>> = HashMap::new();
    for i in &survey_photos {
        by_name.entry(i.file_name.as_str()).or_default().push(i);
    }
    let categories: HashMap<i64, String> = coco
        .categories
        .iter()
        .map(|c| Ok((c.id, check_class(&c.name)?)))
        .collect::<Result<_, ImportError>>()?;
    let mut by_image: HashMap<i64, (&Image, Vec<NewDetection>)> = HashMap::new();
    let mut unmatched = Vec::new();
    let mut ambiguous = Vec::new();
    let mut coco_image: HashMap<i64, &Image> = HashMap::new();
    for img in &coco.images {
        // The exact name first; failing that, its base name (tools export `images/p.jpg`).
        let candidates = by_name
            .get(img.file_name.as_str())
            .or_else(|| {
                let in_folder = img.file_name.contains(['/', '\\']);
                let base = crate::upload::clean_file_name(Some(&img.file_name));
                in_folder.then(|| by_name.get(base.as_str())).flatten()
            })
            .map_or(&[][..], Vec::as_slice);
        let found = match candidates {
            [photo] => Some(*photo),
            [] => None,
            _ => {
                ambiguous.push(img.file_name.clone());
                continue;
            }
        };
        match found {
            Some(photo) => {
                let (w, h) = images::oriented_size(photo);
                if (img.width, img.height) != (w, h) {
                    return Err(ImportError::InvalidMask(format!(
                        "{:?} is {w}x{h}, the COCO file says {}x{}",
                        img.file_name, img.width, img.height
                    )));
                }
                coco_image.insert(img.id, photo);
                by_image.entry(photo.id).or_insert((photo, vec![]));
            }
            None => unmatched.push(img.file_name.clone()),
        }
    }
    for a in &coco.annotations {
        let Some(photo) = coco_image.get(&a.image_id) else {
            continue;
        };
        let class = categories.get(&a.category_id).ok_or_else(|| {
            ImportError::InvalidParameter(format!(
                "annotation {} has an unknown category_id {}",
                a.id, a.category_id
            ))
        })?;
        if let Some(d) = detection(
            photo,
            class,
            &a.segmentation,
            a.score,
            Some(a.id),
            a.iscrowd,
        )? {
            by_image
                .get_mut(&photo.id)
                .expect("every mapped image has an entry")
                .1
                .push(d);
        }
    }
    let mut tx = app.db.write().await?;
    let mut tasks = Vec::new();
    let mut count = 0;
    for (photo, dets) in by_image.values() {
        count += dets.len();
        tasks.push(store(app, &mut tx, photo, dets).await?);
    }
    tx.commit().await?;
    app.wake_workers();
    Ok(Imported {
        tasks,
        detections: count,
        unmatched_file_names: unmatched,
        ambiguous_file_names: ambiguous,
    })
}

/// Replaces one photo's imported detections with `annotations`.
pub async fn onto_image(
    app: &App,
    survey: &Survey,
    image: &Image,
    annotations: &[ImportedAnnotation],
) -> Result<Task, ImportError> {
    external_only(survey)?;
    let mut new = Vec::with_capacity(annotations.len());
    for a in annotations {
        if let Some(d) = detection(
            image,
            &check_class(&a.category)?,
            &a.segmentation,
            a.score,
            a.id,
            a.iscrowd,
        )? {
            new.push(d);
        }
    }
    let mut tx = app.db.write().await?;
    let task = store(app, &mut tx, image, &new).await?;
    tx.commit().await?;
    app.wake_workers();
    Ok(task)
}

fn check_class(name: &str) -> Result<String, ImportError> {
    let name = name.trim();
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if !ok {
        return Err(ImportError::InvalidParameter(format!(
            "{name:?} is not a class name (letters, digits, _ and -)"
        )));
    }
    Ok(name.to_ascii_lowercase())
}

/// Decodes one annotation against the photo's size; a mask that does not fit is refused.
fn detection(
    image: &Image,
    class: &str,
    seg: &Segmentation,
    score: Option<f64>,
    external_id: Option<i64>,
    iscrowd: u8,
) -> Result<Option<NewDetection>, ImportError> {
    if iscrowd > 1 {
        return Err(ImportError::InvalidParameter(format!(
            "annotation {external_id:?}: `iscrowd` is 0 or 1, not {iscrowd}"
        )));
    }
    let (w, h) = images::oriented_size(image);
    let mask = Mask::from_segmentation(seg, w, h).map_err(|e| {
        ImportError::InvalidMask(format!(
            "annotation {external_id:?} on {:?}: {e}",
            image.file_name
        ))
    })?;
    if score.is_some_and(|s| !(0.0..=1.0).contains(&s)) {
        return Err(ImportError::InvalidParameter(
            "`score` must be between 0 and 1".into(),
        ));
    }
    let Some(bbox) = mask.bbox() else {
        return Ok(None);
    };
    Ok(Some(NewDetection {
        class: class.to_string(),
        score,
        bbox,
        area: mask.area(),
        length_px: mask.approx_length(),
        rle: mask.to_rle(),
        mask_width: w,
        mask_height: h,
        external_id,
        model: None,
        width_px: None,
        polygons: None,
        mm_per_px: None,
        crowd: iscrowd == 1,
    }))
}

/// Replaces the photo's imported detections and queues its re-index (then matching, chains).
async fn store(
    app: &App,
    tx: &mut Tx,
    image: &Image,
    new: &[NewDetection],
) -> Result<Task, StoreError> {
    detections::replace(tx, image.id, image.asset_id, "external", new).await?;
    images::set_stage(tx, image.id, images::Stage::Detected).await?;
    let mut task = app.new_task(TaskKind::Index);
    task.asset_id = Some(image.asset_id);
    task.survey_id = Some(image.survey_id);
    task.image_id = Some(image.id);
    tasks::enqueue(tx, &task).await
}

fn external_only(survey: &Survey) -> Result<(), ImportError> {
    if survey.detection != "external" {
        return Err(ImportError::NotExternal(format!(
            "survey {} has `detection: model`; imports go to surveys with `detection: external`",
            survey.id
        )));
    }
    Ok(())
}

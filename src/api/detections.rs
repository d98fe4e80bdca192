//! Detections: import (COCO, for surveys with `detection: external`) and listing.

use std::collections::HashMap;

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::auth::{scope, Authorized};
use super::dto::TaskSummary;
use super::extract::{ApiJson, ApiPath};
use super::images::visible_image;
use super::surveys::visible_survey;
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::jobs::TaskKind;
use crate::store::detections::{self, NewDetection};
use crate::store::images::{self, Image};
use crate::store::{chains, tasks, Tx};
use trestle_core::coco::{CocoFile, Mask, Segmentation};

/// One detection with its COCO RLE mask.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Detection {
    pub id: i64,
    pub image_id: i64,
    pub class: String,
    pub score: Option<f64>,
    /// `[x, y, w, h]`, pixels of the EXIF-oriented photo.
    pub bbox: [i64; 4],
    pub area: i64,
    /// Estimated length of a thin region (a crack), pixels.
    pub length_px: f64,
    pub segmentation: Segmentation,
    /// `external` (imported) or `model`.
    pub source: String,
    /// The annotation id it was imported with.
    pub external_id: Option<i64>,
    /// The chain (physical defect) it belongs to, if matched.
    pub chain_id: Option<i64>,
    /// The model that made it, `name@version` (`GET /v1/models`); null for imported ones.
    pub model: Option<String>,
    /// Simplified outlines in photo pixels, COCO polygon style (model detections).
    pub polygons: Option<Vec<Vec<f64>>>,
    /// Widest point of the region, pixels (model detections).
    pub max_width_px: Option<f64>,
    /// The photo's scale, read from a detected ruler's tick marks; null without one.
    pub mm_per_px: Option<f64>,
    /// `length_px` in millimetres, where the scale is known.
    pub length_mm: Option<f64>,
    /// `max_width_px` in millimetres, where the scale is known.
    pub max_width_mm: Option<f64>,
    /// Imported with COCO `iscrowd: 1` (CVAT writes it for every mask): kept and exported
    /// back as such, and matched and chained like any other detection.
    pub crowd: bool,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct DetectionList {
    pub items: Vec<Detection>,
    pub total: i64,
}

/// `PUT /v1/images/{id}/detections`: the photo's annotations, classes by name.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ImageDetections {
    pub annotations: Vec<ImportedAnnotation>,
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

#[derive(Debug, Serialize, ToSchema)]
pub struct ImportResult {
    pub images_updated: usize,
    pub detections: usize,
    /// File names in the COCO file that match no photo of the survey, neither exactly nor by
    /// their base name (without folders: `images/p.jpg` matches `p.jpg`).
    pub unmatched_file_names: Vec<String>,
    /// File names that several photos of the survey answer to (photos may share a name):
    /// not imported, since which photo is meant is unknown.
    pub ambiguous_file_names: Vec<String>,
    /// The re-index task of each updated photo (matching and chains follow).
    pub tasks: Vec<TaskSummary>,
}

pub fn to_dto(d: detections::Detection, chain_id: Option<i64>) -> Detection {
    Detection {
        id: d.id,
        image_id: d.image_id,
        class: d.class,
        score: d.score,
        bbox: [d.bbox_x, d.bbox_y, d.bbox_w, d.bbox_h],
        area: d.area,
        length_px: d.length_px,
        segmentation: Segmentation::Rle {
            size: [d.mask_height as u32, d.mask_width as u32],
            counts: d.rle,
        },
        source: d.source,
        external_id: d.external_id,
        chain_id,
        polygons: d
            .polygons
            .as_deref()
            .and_then(|p| serde_json::from_str(p).ok()),
        length_mm: d.mm_per_px.map(|s| d.length_px * s),
        max_width_mm: d.mm_per_px.zip(d.width_px).map(|(s, w)| w * s),
        max_width_px: d.width_px,
        mm_per_px: d.mm_per_px,
        model: d.model,
        crowd: d.crowd,
    }
}

fn check_class(name: &str) -> ApiResult<String> {
    let name = name.trim();
    let ok = !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if !ok {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("{name:?} is not a class name (letters, digits, _ and -)"),
        ));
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
) -> ApiResult<Option<NewDetection>> {
    if iscrowd > 1 {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("annotation {external_id:?}: `iscrowd` is 0 or 1, not {iscrowd}"),
        ));
    }
    let (w, h) = images::oriented_size(image);
    let mask = Mask::from_segmentation(seg, w, h).map_err(|e| {
        ApiError::new(
            ErrorCode::InvalidMask,
            format!("annotation {external_id:?} on {:?}: {e}", image.file_name),
        )
    })?;
    if score.is_some_and(|s| !(0.0..=1.0).contains(&s)) {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`score` must be between 0 and 1",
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
    state: &AppState,
    tx: &mut Tx,
    image: &Image,
    new: &[NewDetection],
) -> ApiResult<tasks::Task> {
    detections::replace(tx, image.id, image.asset_id, "external", new).await?;
    images::set_stage(tx, image.id, images::Stage::Detected).await?;
    let mut task = state.queue.new_task(TaskKind::Index);
    task.asset_id = Some(image.asset_id);
    task.survey_id = Some(image.survey_id);
    task.image_id = Some(image.id);
    Ok(tasks::enqueue(tx, &task).await?)
}

fn external_only(survey: &crate::store::surveys::Survey) -> ApiResult<()> {
    if survey.detection != "external" {
        return Err(ApiError::new(
            ErrorCode::SurveyNotExternal,
            format!("survey {} has `detection: model`; imports go to surveys with `detection: external`", survey.id),
        ));
    }
    Ok(())
}

#[utoipa::path(post, path = "/v1/surveys/{survey_id}/detections", tag = "detections", request_body = CocoFile,
    params(("survey_id" = i64, Path, description = "Survey id")),
    responses(
        (status = 202, description = "Imported; each updated photo is re-indexed and re-matched", body = ImportResult),
        (status = 409, description = "The survey's detections come from the models", body = crate::error::ErrorBody),
        (status = 422, description = "A mask does not fit its photo", body = crate::error::ErrorBody),
    ),
    security(("api_key" = ["assets.write"])))]
pub async fn import_survey_detections(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(survey_id): ApiPath<i64>,
    ApiJson(coco): ApiJson<CocoFile>,
) -> ApiResult<(StatusCode, Json<ImportResult>)> {
    let survey = visible_survey(&state, &caller, survey_id).await?;
    external_only(&survey)?;
    let survey_photos = images::for_survey(&state.queue.db, survey_id).await?;
    // Uploaded names are base names already (`clean_file_name`); two photos may share one.
    let mut by_name: HashMap<&str, Vec<&Image>> = HashMap::new();
    for i in &survey_photos {
        by_name.entry(i.file_name.as_str()).or_default().push(i);
    }
    let categories: HashMap<i64, String> = coco
        .categories
        .iter()
        .map(|c| Ok((c.id, check_class(&c.name)?)))
        .collect::<ApiResult<_>>()?;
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
                let base = super::images::clean_file_name(Some(&img.file_name));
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
                    return Err(ApiError::new(
                        ErrorCode::InvalidMask,
                        format!(
                            "{:?} is {w}x{h}, the COCO file says {}x{}",
                            img.file_name, img.width, img.height
                        ),
                    ));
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
            ApiError::new(
                ErrorCode::InvalidParameter,
                format!(
                    "annotation {} has an unknown category_id {}",
                    a.id, a.category_id
                ),
            )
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
    let mut tx = state.queue.db.write().await?;
    let mut summaries = Vec::new();
    let mut count = 0;
    for (photo, dets) in by_image.values() {
        count += dets.len();
        summaries.push(TaskSummary::from(
            &store(&state, &mut tx, photo, dets).await?,
        ));
    }
    tx.commit().await?;
    state.queue.wake_workers();
    Ok((
        StatusCode::ACCEPTED,
        Json(ImportResult {
            images_updated: summaries.len(),
            detections: count,
            unmatched_file_names: unmatched,
            ambiguous_file_names: ambiguous,
            tasks: summaries,
        }),
    ))
}

#[utoipa::path(put, path = "/v1/images/{image_id}/detections", tag = "detections", request_body = ImageDetections,
    params(("image_id" = i64, Path, description = "Image id")),
    responses(
        (status = 202, description = "Replaced; the photo is re-indexed and re-matched", body = TaskSummary),
        (status = 409, description = "The photo's survey takes detections from the models", body = crate::error::ErrorBody),
        (status = 422, description = "A mask does not fit the photo", body = crate::error::ErrorBody),
    ),
    security(("api_key" = ["assets.write"])))]
pub async fn put_image_detections(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(image_id): ApiPath<i64>,
    ApiJson(body): ApiJson<ImageDetections>,
) -> ApiResult<(StatusCode, Json<TaskSummary>)> {
    let image = visible_image(&state, &caller, image_id).await?;
    let survey = visible_survey(&state, &caller, image.survey_id).await?;
    external_only(&survey)?;
    let mut new = Vec::with_capacity(body.annotations.len());
    for a in &body.annotations {
        if let Some(d) = detection(
            &image,
            &check_class(&a.category)?,
            &a.segmentation,
            a.score,
            a.id,
            a.iscrowd,
        )? {
            new.push(d);
        }
    }
    let mut tx = state.queue.db.write().await?;
    let task = store(&state, &mut tx, &image, &new).await?;
    tx.commit().await?;
    state.queue.wake_workers();
    Ok((StatusCode::ACCEPTED, Json((&task).into())))
}

#[utoipa::path(get, path = "/v1/images/{image_id}/detections", tag = "detections",
    params(("image_id" = i64, Path, description = "Image id")),
    responses((status = 200, body = DetectionList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_image_detections(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(image_id): ApiPath<i64>,
) -> ApiResult<Json<DetectionList>> {
    let image = visible_image(&state, &caller, image_id).await?;
    let chain_of = chains::memberships(&state.queue.db, image.asset_id).await?;
    let items: Vec<Detection> = detections::for_image(&state.queue.db, image_id)
        .await?
        .into_iter()
        .map(|d| {
            let chain = chain_of.get(&d.id).copied();
            to_dto(d, chain)
        })
        .collect();
    Ok(Json(DetectionList {
        total: items.len() as i64,
        items,
    }))
}

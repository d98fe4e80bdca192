//! Detections: import (COCO, for surveys with `detection: external`) and listing.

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
pub use crate::import::ImportedAnnotation;
use crate::import::{self, ImportError};
use crate::store::chains;
use crate::store::detections;
use trestle_core::coco::{CocoFile, Segmentation};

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
#[schema(example = json!({"annotations": [{"id": 1, "category": "crack", "segmentation": [[120.0, 80.0, 410.0, 96.0, 412.0, 104.0, 121.0, 90.0]], "score": 0.93}]}))]
pub struct ImageDetections {
    pub annotations: Vec<ImportedAnnotation>,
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
    let (length_mm, max_width_mm) = (d.length_mm(), d.max_width_mm());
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
        length_mm,
        max_width_mm,
        max_width_px: d.width_px,
        mm_per_px: d.mm_per_px,
        model: d.model,
        crowd: d.crowd,
    }
}

fn import_error(e: ImportError) -> ApiError {
    match e {
        ImportError::InvalidParameter(m) => ApiError::new(ErrorCode::InvalidParameter, m),
        ImportError::InvalidMask(m) => ApiError::new(ErrorCode::InvalidMask, m),
        ImportError::NotExternal(m) => ApiError::new(ErrorCode::SurveyNotExternal, m),
        ImportError::Store(e) => e.into(),
    }
}

/// Import detections for a survey
///
/// A COCO file from a labelling tool, matched to the survey's photos by file name; all or nothing. Only for surveys with `detection: external`.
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
    let imported = import::into_survey(&state.app, &survey, &coco)
        .await
        .map_err(import_error)?;
    Ok((
        StatusCode::ACCEPTED,
        Json(ImportResult {
            images_updated: imported.tasks.len(),
            detections: imported.detections,
            unmatched_file_names: imported.unmatched_file_names,
            ambiguous_file_names: imported.ambiguous_file_names,
            tasks: imported.tasks.iter().map(TaskSummary::from).collect(),
        }),
    ))
}

/// Replace one photo's detections
///
/// The photo's imported detections are replaced by these annotations, and it is matched again. Only for surveys with `detection: external`.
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
    let task = import::onto_image(&state.app, &survey, &image, &body.annotations)
        .await
        .map_err(import_error)?;
    Ok((StatusCode::ACCEPTED, Json((&task).into())))
}

/// List one photo's detections
///
/// Each with its mask (COCO RLE), outlines, measurements and the chain it belongs to.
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
    let chain_of = chains::memberships(&state.app.db, image.asset_id).await?;
    let items: Vec<Detection> = detections::for_image(&state.app.db, image_id)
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

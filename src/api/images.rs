//! Photos: upload (multipart, streamed), metadata, the original file and its thumbnail.

use axum::extract::multipart::{Multipart, MultipartError, MultipartRejection};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use chrono::{DateTime, Utc};
use serde::Serialize;
use utoipa::ToSchema;

use super::auth::{scope, Authorized, Caller};
use super::dto::{list_type, paged, ts, ts_opt, PageQuery, TaskSummary};
use super::extract::{ApiPath, ApiQuery};
use super::surveys::visible_survey;
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::jobs::purge;
use crate::store::{images, tasks, StoreError};
use crate::upload::{self, clean_file_name, Incoming, IntakeError, Outcome, Rejection};

#[derive(Debug, Serialize, ToSchema)]
pub struct Gps {
    pub lat: f64,
    pub lon: f64,
    pub alt: Option<f64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Gimbal {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

/// What the photo's EXIF and XMP say; null where absent or absurd.
#[derive(Debug, Serialize, ToSchema)]
pub struct ExifInfo {
    /// Capture time as the camera recorded it (`YYYY-MM-DDTHH:MM:SS`, offset when known).
    pub captured_at: Option<String>,
    pub gps: Option<Gps>,
    pub camera_make: Option<String>,
    pub camera_model: Option<String>,
    /// EXIF orientation, 1..=8.
    pub orientation: Option<i64>,
    /// DJI gimbal angles in degrees, from XMP.
    pub gimbal: Option<Gimbal>,
}

/// Where the photo is in the pipeline; null steps have not run yet.
#[derive(Debug, Serialize, ToSchema)]
pub struct Pipeline {
    pub ingested_at: Option<DateTime<Utc>>,
    pub detected_at: Option<DateTime<Utc>>,
    pub indexed_at: Option<DateTime<Utc>>,
    pub matched_at: Option<DateTime<Utc>>,
    pub failed_at: Option<DateTime<Utc>>,
    pub last_error: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Image {
    pub id: i64,
    pub asset_id: i64,
    pub survey_id: i64,
    /// The name the file was uploaded with.
    pub file_name: String,
    pub sha256: String,
    pub content_type: String,
    pub byte_size: i64,
    pub width: i64,
    pub height: i64,
    pub created_at: DateTime<Utc>,
    pub exif: ExifInfo,
    pub pipeline: Pipeline,
    /// Detections of defect classes on the photo (rulers and gauges not counted). Given in
    /// survey listings (`GET /v1/surveys/{survey_id}/images`); null elsewhere.
    pub defects: Option<i64>,
}

impl From<images::Image> for Image {
    fn from(i: images::Image) -> Self {
        let gps = match (i.gps_lat, i.gps_lon) {
            (Some(lat), Some(lon)) => Some(Gps {
                lat,
                lon,
                alt: i.gps_alt,
            }),
            _ => None,
        };
        let gimbal = match (i.gimbal_yaw, i.gimbal_pitch, i.gimbal_roll) {
            (Some(yaw), Some(pitch), Some(roll)) => Some(Gimbal { yaw, pitch, roll }),
            _ => None,
        };
        Self {
            id: i.id,
            asset_id: i.asset_id,
            survey_id: i.survey_id,
            file_name: i.file_name,
            sha256: i.sha256,
            content_type: i.content_type,
            byte_size: i.byte_size,
            width: i.width,
            height: i.height,
            created_at: ts(i.created_at),
            exif: ExifInfo {
                captured_at: i.captured_at,
                gps,
                camera_make: i.camera_make,
                camera_model: i.camera_model,
                orientation: i.orientation,
                gimbal,
            },
            pipeline: Pipeline {
                ingested_at: ts_opt(i.ingested_at),
                detected_at: ts_opt(i.detected_at),
                indexed_at: ts_opt(i.indexed_at),
                matched_at: ts_opt(i.matched_at),
                failed_at: ts_opt(i.failed_at),
                last_error: i.last_error,
            },
            defects: None,
        }
    }
}

list_type!(ImageList, Image);

#[derive(Debug, Clone, Copy, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum UploadStatus {
    Created,
    Duplicate,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct UploadedFile {
    pub file_name: String,
    /// `duplicate`: the asset already holds these bytes; `image` is the existing one.
    pub status: UploadStatus,
    pub image_id: i64,
    pub image: Image,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct UploadResult {
    pub files: Vec<UploadedFile>,
    pub created: usize,
    pub duplicates: usize,
}

/// The multipart form: one or many `file` parts.
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct UploadForm {
    #[schema(value_type = Vec<String>, format = Binary, min_items = 1)]
    file: Vec<Vec<u8>>,
}

fn not_found(id: i64) -> ApiError {
    ApiError::new(
        ErrorCode::ImageNotFound,
        format!("image {id} does not exist"),
    )
}

/// The image, if it exists and the caller may see its asset.
pub async fn visible_image(state: &AppState, caller: &Caller, id: i64) -> ApiResult<images::Image> {
    let image = images::get(&state.app.db, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    caller.check_asset(image.asset_id, not_found(id))?;
    Ok(image)
}

fn multipart_error(e: MultipartError) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::new(
            ErrorCode::PayloadTooLarge,
            "the upload is larger than the request limit",
        )
    } else {
        ApiError::new(
            ErrorCode::InvalidMultipart,
            format!("malformed multipart body: {}", e.body_text()),
        )
    }
}

/// A file-system error, classified as the store classifies it (a full disk is 507).
pub(super) fn io_error(e: std::io::Error) -> ApiError {
    StoreError::from(e).into()
}

pub(super) fn intake_error(e: IntakeError, limits: &crate::config::Limits) -> ApiError {
    match e {
        IntakeError::Rejected {
            index,
            file_name,
            reason,
        } => {
            let which = format!("file {} ({file_name:?})", index + 1);
            match reason {
                Rejection::Empty => {
                    ApiError::new(ErrorCode::EmptyFile, format!("{which} is empty"))
                }
                Rejection::Unsupported => ApiError::new(
                    ErrorCode::UnsupportedMediaType,
                    format!("{which} is not a JPEG, PNG or TIFF image"),
                ),
                Rejection::NameMismatch(format) => ApiError::new(
                    ErrorCode::MediaTypeMismatch,
                    format!(
                        "{which} holds {} data but its name says otherwise",
                        format.mime()
                    ),
                ),
                Rejection::TooLarge {
                    width,
                    height,
                    limit,
                } => ApiError::new(
                    ErrorCode::ImageTooLarge,
                    format!("{which} is {width}x{height} pixels, over the limit of {limit} pixels"),
                ),
                Rejection::Corrupt(msg) => {
                    ApiError::new(ErrorCode::UndecodableImage, format!("{which}: {msg}"))
                }
            }
        }
        IntakeError::QueueFull => ApiError::new(
            ErrorCode::QueueFull,
            format!(
                "the task queue holds {} unfinished tasks; try again later",
                limits.max_pending_tasks
            ),
        )
        .retry_after(30),
        IntakeError::Store(e) => e.into(),
    }
}

/// Upload photos to a survey
///
/// A multipart form of up to `limits.max_files_per_request` files (JPEG, PNG or TIFF), all checked before any is stored: all or nothing. Each stored photo is ingested, detected, indexed and matched by tasks.
#[utoipa::path(post, path = "/v1/surveys/{survey_id}/images", tag = "images",
    params(("survey_id" = i64, Path, description = "Survey id")),
    request_body(content = UploadForm, content_type = "multipart/form-data",
        description = "One or many `file` parts; each keeps its file name. All-or-nothing: one bad file refuses the request."),
    responses(
        (status = 201, description = "At least one new image", body = UploadResult),
        (status = 200, description = "Every file was already there", body = UploadResult),
        (status = 413, description = "A file, the request or the number of files is over its limit", body = crate::error::ErrorBody),
        (status = 415, description = "Not a supported image, or its name contradicts its content", body = crate::error::ErrorBody),
        (status = 422, description = "Undecodable, or over the pixel limit", body = crate::error::ErrorBody),
        (status = 507, description = "The server's disk is low: nothing was stored (Retry-After)", body = crate::error::ErrorBody),
    ),
    security(("api_key" = ["images.upload"])))]
pub async fn upload_images(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::ImagesUpload>,
    ApiPath(survey_id): ApiPath<i64>,
    headers: axum::http::HeaderMap,
    multipart: Result<Multipart, MultipartRejection>,
) -> ApiResult<Response> {
    let content_length = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let survey = visible_survey(&state, &caller, survey_id).await?;
    let mut multipart = multipart.map_err(|e| {
        ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!("expected a multipart/form-data body: {}", e.body_text()),
        )
    })?;
    let limits = &state.app.config.limits;
    let free = state.app.blobs.spool_free_bytes().map_err(io_error)?;
    let declared = content_length.unwrap_or(0);
    if free < limits.min_free_disk_bytes.saturating_add(declared) {
        return Err(ApiError::new(
            ErrorCode::InsufficientStorage,
            format!(
                "the server is low on storage ({} MiB free, {} MiB kept in reserve): nothing was stored",
                free >> 20,
                limits.min_free_disk_bytes >> 20
            ),
        )
        .retry_after(300));
    }
    let mut incoming = Vec::new();
    while let Some(mut field) = multipart.next_field().await.map_err(multipart_error)? {
        if field.name() != Some("file") {
            return Err(ApiError::new(
                ErrorCode::InvalidMultipart,
                format!(
                    "unexpected form field {:?}: send each photo as a `file` part",
                    field.name().unwrap_or("")
                ),
            ));
        }
        if incoming.len() >= limits.max_files_per_request {
            return Err(ApiError::new(
                ErrorCode::TooManyFiles,
                format!("at most {} files per request", limits.max_files_per_request),
            ));
        }
        let file_name = clean_file_name(field.file_name());
        let mut blob = state.app.blobs.begin().await.map_err(io_error)?;
        while let Some(chunk) = field.chunk().await.map_err(multipart_error)? {
            if blob.size + chunk.len() as u64 > limits.max_file_bytes {
                return Err(ApiError::new(
                    ErrorCode::PayloadTooLarge,
                    format!(
                        "{file_name:?} is larger than the file limit of {} bytes",
                        limits.max_file_bytes
                    ),
                ));
            }
            blob.write(&chunk).await.map_err(io_error)?;
        }
        let written = blob.finish().await.map_err(io_error)?;
        incoming.push(Incoming {
            file_name,
            blob: written,
        });
    }
    if incoming.is_empty() {
        return Err(ApiError::new(
            ErrorCode::MissingFile,
            "the form holds no `file` part",
        ));
    }
    let accepted = upload::accept(&state.app, &state.requests, &survey, incoming)
        .await
        .map_err(|e| intake_error(e, limits))?;
    let created = accepted
        .iter()
        .filter(|a| a.outcome == Outcome::Created)
        .count();
    let result = UploadResult {
        duplicates: accepted.len() - created,
        created,
        files: accepted
            .into_iter()
            .map(|a| UploadedFile {
                file_name: a.file_name,
                status: match a.outcome {
                    Outcome::Created => UploadStatus::Created,
                    Outcome::Duplicate => UploadStatus::Duplicate,
                },
                image_id: a.image.id,
                image: a.image.into(),
            })
            .collect(),
    };
    let status = if created > 0 {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(result)).into_response())
}

/// List a survey's photos
///
/// With each photo's EXIF, size and where its pipeline stands.
#[utoipa::path(get, path = "/v1/surveys/{survey_id}/images", tag = "images",
    params(("survey_id" = i64, Path, description = "Survey id"), PageQuery),
    responses((status = 200, body = ImageList, headers(("Link" = String, description = "`<url>; rel=\"next\"`: the next page by cursor, when this page is full")))),
    security(("api_key" = ["assets.read"])))]
pub async fn list_images(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(survey_id): ApiPath<i64>,
    ApiQuery(query): ApiQuery<PageQuery>,
) -> ApiResult<Response> {
    let page = query.page()?;
    visible_survey(&state, &caller, survey_id).await?;
    let (rows, total) = images::list_by_survey(&state.app.db, survey_id, page).await?;
    let defects = crate::store::detections::defects_per_image(&state.app.db, survey_id).await?;
    let (count, last) = (rows.len(), rows.last().map(|i| i.id));
    let list = ImageList::new(
        rows.into_iter()
            .map(|i| {
                let n = defects.get(&i.id).copied().unwrap_or(0);
                Image {
                    defects: Some(n),
                    ..i.into()
                }
            })
            .collect(),
        total,
        page,
    );
    let path = format!("/v1/surveys/{survey_id}/images");
    Ok(paged(list, &path, page, count, last, &[]))
}

/// Get a photo's record
///
/// Its EXIF (time, GPS, gimbal), size, hash and pipeline stages.
#[utoipa::path(get, path = "/v1/images/{image_id}", tag = "images",
    params(("image_id" = i64, Path, description = "Image id")),
    responses((status = 200, body = Image)),
    security(("api_key" = ["assets.read"])))]
pub async fn get_image(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Image>> {
    Ok(Json(visible_image(&state, &caller, id).await?.into()))
}

/// Delete a photo
///
/// Its rows and detections go at once; a `purge` task removes its file if no other photo has the same bytes, and the asset's chains are rebuilt.
#[utoipa::path(delete, path = "/v1/images/{image_id}", tag = "images",
    params(("image_id" = i64, Path, description = "Image id")),
    responses((status = 202, description = "Deleted; the task removes its files", body = TaskSummary)),
    security(("api_key" = ["assets.write"])))]
pub async fn delete_image(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<(StatusCode, Json<TaskSummary>)> {
    visible_image(&state, &caller, id).await?;
    let task = purge::delete(&state.app, tasks::Owner::Image(id))
        .await?
        .ok_or_else(|| not_found(id))?;
    Ok((StatusCode::ACCEPTED, Json((&task).into())))
}

#[cfg(test)]
mod tests;

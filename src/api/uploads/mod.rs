//! Resumable uploads for field tablets on bad links: the tus 1.0 protocol (core, creation,
//! checksum, termination) on `/v1/surveys/{id}/uploads`. Each upload is one photo. Its bytes
//! are kept as they arrive, so a connection that drops at 90 % resumes from there (`HEAD`
//! tells the offset). Once complete the photo is checked and stored exactly as a multipart
//! upload's file (`upload::accept`), and the answer names its image. Incomplete uploads expire
//! after `limits.upload_expiry_hours`. Only the key that created an upload sees it.

use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use base64::Engine;
use futures_util::StreamExt;
use serde::Serialize;

use super::auth::{scope, Authorized, Caller};
use super::dto::ts;
use super::extract::ApiPath;
use super::images::{intake_error, io_error};
use super::surveys::visible_survey;
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::blobs::Blob;
use crate::store::uploads::{self, NewUpload, Upload};
use crate::upload::{accept, clean_file_name, Incoming, Outcome};

mod checksum;
mod writers;
use checksum::{checksum, CHECKSUMS};
pub use writers::{Writer, Writers};

const TUS_VERSION: &str = "1.0.0";
const EXTENSIONS: &str = "creation,checksum,termination";
/// On the answer that completes an upload, and on `HEAD` after it: the photo it became.
pub const IMAGE_ID: &str = "trestle-image-id";

fn tus_headers(response: &mut Response) {
    let h = response.headers_mut();
    h.insert("tus-resumable", HeaderValue::from_static(TUS_VERSION));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
}

fn with(mut response: Response, headers: &[(&str, String)]) -> Response {
    tus_headers(&mut response);
    for (name, value) in headers {
        if let (Ok(name), Ok(value)) = (HeaderName::try_from(*name), HeaderValue::from_str(value)) {
            response.headers_mut().insert(name, value);
        }
    }
    response
}

/// Every request but `OPTIONS` says which protocol version it speaks.
fn check_version(headers: &HeaderMap) -> ApiResult<()> {
    match headers.get("tus-resumable").and_then(|v| v.to_str().ok()) {
        Some(TUS_VERSION) => Ok(()),
        _ => Err(ApiError::new(
            ErrorCode::TusVersionUnsupported,
            "send `Tus-Resumable: 1.0.0`: the only tus version served",
        )),
    }
}

fn header_u64(headers: &HeaderMap, name: &str) -> ApiResult<Option<u64>> {
    match headers.get(name) {
        None => Ok(None),
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|s| s.trim().parse::<u64>().ok())
            .map(Some)
            .ok_or_else(|| {
                ApiError::new(
                    ErrorCode::InvalidParameter,
                    format!("`{name}` must be a non-negative integer"),
                )
            }),
    }
}

/// `Upload-Metadata`: comma-separated `key base64(value)` pairs; the file name is `filename`
/// (or `name`).
fn file_name(headers: &HeaderMap) -> ApiResult<String> {
    let Some(raw) = headers.get("upload-metadata") else {
        return Ok(clean_file_name(None));
    };
    let bad = || {
        ApiError::new(
            ErrorCode::InvalidParameter,
            "`Upload-Metadata` is not `key base64,…`",
        )
    };
    let raw = raw.to_str().map_err(|_| bad())?;
    for pair in raw.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let mut parts = pair.splitn(2, ' ');
        let key = parts.next().ok_or_else(bad)?;
        let value = match parts.next() {
            Some(v) => base64::engine::general_purpose::STANDARD
                .decode(v.trim())
                .map_err(|_| bad())?,
            None => Vec::new(),
        };
        if key == "filename" || key == "name" {
            return Ok(clean_file_name(Some(&String::from_utf8_lossy(&value))));
        }
    }
    Ok(clean_file_name(None))
}

/// The upload, if it exists and the caller created it (else 404, as if it did not exist).
async fn own_upload(state: &AppState, caller: &Caller, id: &str) -> ApiResult<Upload> {
    let not_found = || {
        ApiError::new(
            ErrorCode::UploadNotFound,
            format!("upload {id} does not exist"),
        )
    };
    if id.len() != 32 || !id.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(not_found());
    }
    let upload = uploads::get(&state.app.db, id)
        .await?
        .ok_or_else(not_found)?;
    if upload.key_id != caller.key_id {
        return Err(not_found());
    }
    Ok(upload)
}

/// How long a request waits for the one writing its upload to let go: a request that hangs
/// on a dead link lets go at once; one completing its photo takes a few seconds.
const TAKE_OVER_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Holds the caller's upload `id` for this request (see `writers`), then reads it: what the
/// previous holder wrote is settled.
async fn hold_own_upload(
    state: &AppState,
    caller: &Caller,
    id: &str,
) -> ApiResult<(Writer, Upload)> {
    // Only the owner may make its writer let go.
    own_upload(state, caller, id).await?;
    let writer = state
        .upload_writers
        .hold(id, TAKE_OVER_WAIT)
        .await
        .ok_or_else(|| {
            ApiError::new(
                ErrorCode::UploadInUse,
                "another request is writing this upload; try again shortly",
            )
            .retry_after(5)
        })?;
    Ok((writer, own_upload(state, caller, id).await?))
}

/// The caller's upload and the bytes it holds, read once whoever was writing it let go.
async fn settled_upload(state: &AppState, caller: &Caller, id: &str) -> ApiResult<(Upload, u64)> {
    let (_writer, upload) = hold_own_upload(state, caller, id).await?;
    let offset = offset_of(state, &upload).await?;
    Ok((upload, offset))
}

/// Bytes an upload holds: all of them once it became a photo.
async fn offset_of(state: &AppState, upload: &Upload) -> ApiResult<u64> {
    if upload.image_id.is_some() {
        return Ok(upload.length as u64);
    }
    Ok(state
        .app
        .blobs
        .upload_len(&upload.id)
        .await
        .map_err(io_error)?
        .unwrap_or(0))
}

fn expires(upload: &Upload) -> String {
    ts(upload.expires_at).to_rfc2822()
}

/// The server's tus capabilities.
pub async fn options() -> Response {
    with(
        StatusCode::NO_CONTENT.into_response(),
        &[
            ("tus-version", TUS_VERSION.into()),
            ("tus-extension", EXTENSIONS.into()),
            ("tus-checksum-algorithm", CHECKSUMS.into()),
        ],
    )
}

/// Creation: `POST /v1/surveys/{id}/uploads` with `Upload-Length` (and `Upload-Metadata`
/// for the file name) answers 201 with the upload's `Location`.
pub async fn create(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::ImagesUpload>,
    ApiPath(survey_id): ApiPath<i64>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    check_version(&headers)?;
    let survey = visible_survey(&state, &caller, survey_id).await?;
    let limits = &state.app.config.limits;
    if headers.contains_key("upload-defer-length") {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`Upload-Defer-Length` is not supported: send `Upload-Length`",
        ));
    }
    let length = header_u64(&headers, "upload-length")?
        .ok_or_else(|| ApiError::new(ErrorCode::InvalidParameter, "`Upload-Length` is required"))?;
    if length == 0 {
        return Err(ApiError::new(
            ErrorCode::EmptyFile,
            "`Upload-Length` is 0: a photo has bytes",
        ));
    }
    if length > limits.max_file_bytes {
        return Err(ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!(
                "the photo is over the limit of {} bytes",
                limits.max_file_bytes
            ),
        ));
    }
    let file_name = file_name(&headers)?;
    let id = uuid::Uuid::new_v4().simple().to_string();
    let upload = uploads::create(
        &state.app.db,
        &NewUpload {
            id: &id,
            survey_id: survey.id,
            key_id: caller.key_id,
            length: length as i64,
            file_name: &file_name,
            expires_at: crate::store::now_ms()
                .saturating_add(crate::store::hours_ms(limits.upload_expiry_hours)),
        },
    )
    .await?;
    Ok(with(
        StatusCode::CREATED.into_response(),
        &[
            ("location", format!("/v1/uploads/{id}")),
            ("upload-expires", expires(&upload)),
        ],
    ))
}

/// `HEAD /v1/uploads/{id}`: how many bytes arrived (`Upload-Offset`), to resume from there.
pub async fn head(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::ImagesUpload>,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    check_version(&headers)?;
    let (upload, offset) = settled_upload(&state, &caller, &id).await?;
    let mut out = vec![
        ("upload-offset", offset.to_string()),
        ("upload-length", upload.length.to_string()),
        ("upload-expires", expires(&upload)),
    ];
    if let Some(image) = upload.image_id {
        out.push((IMAGE_ID, image.to_string()));
    }
    Ok(with(StatusCode::OK.into_response(), &out))
}

/// Why a PATCH's body ended before its end.
enum Cut {
    Dropped(String),
    TakenOver,
}

/// `PATCH /v1/uploads/{id}`: the next bytes, at `Upload-Offset`. The bytes that complete the
/// upload make it a photo: checked and stored as a multipart upload's file would be, its id
/// in `Trestle-Image-Id`.
pub async fn patch(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::ImagesUpload>,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    check_version(&headers)?;
    let (writer, upload) = hold_own_upload(&state, &caller, &id).await?;
    if headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        != Some("application/offset+octet-stream")
    {
        return Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            "a PATCH sends `Content-Type: application/offset+octet-stream`",
        ));
    }
    let offset = header_u64(&headers, "upload-offset")?
        .ok_or_else(|| ApiError::new(ErrorCode::InvalidParameter, "`Upload-Offset` is required"))?;
    let mut sum = checksum(&headers)?;
    let held = offset_of(&state, &upload).await?;
    if upload.image_id.is_some() || offset != held {
        return Err(ApiError::new(
            ErrorCode::UploadOffsetMismatch,
            format!("the upload holds {held} bytes: send them from offset {held}"),
        ));
    }
    let limits = &state.app.config.limits;
    let length = upload.length as u64;
    let free = state.app.blobs.spool_free_bytes().map_err(io_error)?;
    if free < limits.min_free_disk_bytes.saturating_add(length - offset) {
        return Err(ApiError::new(
            ErrorCode::InsufficientStorage,
            "the server is low on storage: nothing of this request was stored",
        )
        .retry_after(300));
    }
    let blobs = &state.app.blobs;
    let mut file = match blobs.extend_upload(&id, offset).await {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::InvalidInput => {
            return Err(ApiError::new(
                ErrorCode::UploadOffsetMismatch,
                e.to_string(),
            ))
        }
        Err(e) => return Err(io_error(e)),
    };
    let mut stream = body.into_data_stream();
    let mut cut = None;
    loop {
        let next = tokio::select! {
            biased; // The body first (bytes here are kept), then a new request's let-go.
            next = stream.next() => next,
            () = writer.asked_to_let_go() => {
                cut = Some(Cut::TakenOver);
                break;
            }
        };
        let chunk = match next {
            None => break,
            Some(Ok(c)) => c,
            // The connection dropped: what arrived is kept, and the client resumes there.
            Some(Err(e)) => {
                cut = Some(Cut::Dropped(e.to_string()));
                break;
            }
        };
        if file.len + chunk.len() as u64 > length {
            file.truncate(offset).await.map_err(io_error)?;
            return Err(ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!("the bytes run past `Upload-Length` ({length}): none of them was kept"),
            ));
        }
        if let Some(sum) = &mut sum {
            sum.update(&chunk);
        }
        file.write(&chunk).await.map_err(io_error)?;
    }
    if let Some(sum) = sum {
        if cut.is_some() {
            // Part of a chunk cannot be checked against the chunk's checksum: none of it is kept.
            file.truncate(offset).await.map_err(io_error)?;
        } else if !sum.matches() {
            file.truncate(offset).await.map_err(io_error)?;
            let mut refused = ApiError::new(
                ErrorCode::ChecksumMismatch,
                "the bytes do not hash to `Upload-Checksum`: none of them was kept; send them again",
            )
            .into_response();
            *refused.status_mut() = StatusCode::from_u16(460).unwrap_or(StatusCode::BAD_REQUEST);
            return Ok(with(refused, &[]));
        }
    }
    file.sync().await.map_err(io_error)?;
    let now = file.len;
    drop(file);
    match cut {
        Some(Cut::Dropped(e)) => {
            tracing::info!(upload = %id, offset = now, error = %e, "an upload's connection dropped; kept what arrived");
            return Err(ApiError::new(
                ErrorCode::BadRequest,
                "the body was cut off; resume from `HEAD`'s offset",
            ));
        }
        Some(Cut::TakenOver) => {
            tracing::info!(upload = %id, offset = now, "an upload was taken over by a new request; kept what arrived");
            return Err(ApiError::new(
                ErrorCode::UploadInUse,
                "a new request took this upload over; what arrived before it was kept",
            ));
        }
        None => {}
    }
    let mut out = vec![
        ("upload-offset", now.to_string()),
        ("upload-expires", expires(&upload)),
    ];
    if now == length {
        let image = complete(&state, &upload).await?;
        out.push((IMAGE_ID, image.to_string()));
    }
    Ok(with(StatusCode::NO_CONTENT.into_response(), &out))
}

/// The complete upload, accepted as a photo of its survey; its image id.
async fn complete(state: &AppState, upload: &Upload) -> ApiResult<i64> {
    let app = &state.app;
    let survey = crate::store::surveys::get(&app.db, upload.survey_id)
        .await?
        .ok_or_else(|| {
            ApiError::new(ErrorCode::SurveyNotFound, "the upload's survey was deleted")
        })?;
    let blob = app
        .blobs
        .complete_upload(&upload.id)
        .await
        .map_err(io_error)?;
    let incoming = vec![Incoming {
        file_name: upload.file_name.clone(),
        blob,
    }];
    let accepted = match accept(app, &state.requests, &survey, incoming).await {
        Ok(mut accepted) => accepted.remove(0),
        Err(e) => {
            // Refused as a multipart upload would be: nothing stored, the upload gone.
            uploads::delete(&app.db, &upload.id).await?;
            return Err(intake_error(e, &app.config.limits));
        }
    };
    let outcome = match accepted.outcome {
        Outcome::Created => "created",
        Outcome::Duplicate => "duplicate",
    };
    let mut tx = app.db.write().await?;
    uploads::finish(&mut tx, &upload.id, accepted.image.id, outcome).await?;
    tx.commit().await?;
    Ok(accepted.image.id)
}

/// Termination: `DELETE /v1/uploads/{id}` drops an upload and the bytes it holds (a photo it
/// already became stays).
pub async fn terminate(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::ImagesUpload>,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    check_version(&headers)?;
    let (_writer, upload) = hold_own_upload(&state, &caller, &id).await?;
    uploads::delete(&state.app.db, &upload.id).await?;
    state
        .app
        .blobs
        .remove(Blob::Upload(&upload.id))
        .await
        .map_err(io_error)?;
    Ok(with(StatusCode::NO_CONTENT.into_response(), &[]))
}

/// A resumable upload, as JSON.
#[derive(Debug, Serialize)]
pub struct ResumableUpload {
    pub upload_id: String,
    pub survey_id: i64,
    pub file_name: String,
    /// Bytes received.
    pub offset: u64,
    /// Bytes declared.
    pub length: i64,
    /// The photo it became, once complete.
    pub image_id: Option<i64>,
    /// `created`, or `duplicate` where the same bytes were in the asset already.
    pub outcome: Option<String>,
    pub expires_at: chrono::DateTime<chrono::Utc>,
}

/// `GET /v1/uploads/{id}`: how far the upload has come, and the photo it became once
/// complete, as JSON.
pub async fn get_upload(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::ImagesUpload>,
    ApiPath(id): ApiPath<String>,
) -> ApiResult<Json<ResumableUpload>> {
    let (upload, offset) = settled_upload(&state, &caller, &id).await?;
    Ok(Json(ResumableUpload {
        offset,
        expires_at: ts(upload.expires_at),
        upload_id: upload.id,
        survey_id: upload.survey_id,
        file_name: upload.file_name,
        length: upload.length,
        image_id: upload.image_id,
        outcome: upload.outcome,
    }))
}

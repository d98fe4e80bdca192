//! A photo's bytes: the original as uploaded and its thumbnail, with ETags (304 on
//! If-None-Match) and the headers a download needs.

use super::images::{io_error, visible_image};
use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use super::auth::{scope, Authorized};
use super::extract::ApiPath;
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::jobs::ingest::THUMBNAIL_SIDE;
use crate::store::blobs::{Blob, BlobStore};

/// Sends a stored blob, or 304 when the client holds it (If-None-Match).
pub(super) async fn send_blob(
    blobs: &dyn BlobStore,
    blob: Blob<'_>,
    content_type: &str,
    etag: &str,
    headers: &HeaderMap,
    extra: &[(header::HeaderName, String)],
) -> ApiResult<Response> {
    let etag = format!("\"{etag}\"");
    if super::etag::listed(headers.get(header::IF_NONE_MATCH), &etag) {
        return Ok((StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response());
    }
    let reading = blobs
        .read(blob)
        .await
        .map_err(ApiError::internal)?
        .ok_or_else(|| ApiError::internal(format!("{blob:?} is not stored")))?;
    let len = reading.len;
    let mut response = Body::from_stream(reading.chunks).into_response();
    let h = response.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_str(content_type).map_err(ApiError::internal)?,
    );
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    h.insert(
        header::ETAG,
        HeaderValue::from_str(&etag).map_err(ApiError::internal)?,
    );
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("private, max-age=31536000, immutable"),
    );
    for (name, value) in extra {
        if let Ok(value) = HeaderValue::from_str(value) {
            h.insert(name, value);
        }
    }
    Ok(response)
}

/// Download a photo
///
/// The original bytes as uploaded, with its content type and an ETag.
#[utoipa::path(get, path = "/v1/images/{image_id}/file", tag = "images",
    params(("image_id" = i64, Path, description = "Image id")),
    responses((status = 200, description = "The original bytes, as uploaded", content_type = "image/*", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn get_image_file(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let image = visible_image(&state, &caller, id).await?;
    let ascii: String = image
        .file_name
        .chars()
        .map(|c| {
            if c.is_ascii_graphic() && c != '"' && c != '\\' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let disposition = format!("attachment; filename=\"{ascii}\"");
    send_blob(
        state.app.blobs.as_ref(),
        Blob::Photo(&image.sha256),
        &image.content_type,
        &image.sha256,
        &headers,
        &[(header::CONTENT_DISPOSITION, disposition)],
    )
    .await
}

/// Get a photo's thumbnail
///
/// A JPEG at most 320 px on its long side, EXIF orientation applied.
#[utoipa::path(get, path = "/v1/images/{image_id}/thumbnail", tag = "images",
    params(("image_id" = i64, Path, description = "Image id")),
    responses((status = 200, description = "An upright JPEG, long side 320 px", content_type = "image/jpeg", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn get_image_thumbnail(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let image = visible_image(&state, &caller, id).await?;
    let blobs = state.app.blobs.as_ref();
    let thumbnail = Blob::Thumbnail(&image.sha256);
    if !blobs.exists(thumbnail).await.unwrap_or(false) {
        // Not ingested yet: make it now rather than make the viewer wait.
        let source = blobs
            .local_file(Blob::Photo(&image.sha256))
            .await
            .map_err(io_error)?;
        let max_pixels = state.app.config.limits.max_pixels;
        let jpeg = state
            .app
            .cpu
            .run(move || {
                crate::jobs::ingest::make_thumbnail(source.path(), max_pixels, THUMBNAIL_SIDE)
            })
            .await
            .map_err(ApiError::internal)?
            .map_err(|e| ApiError::new(ErrorCode::UndecodableImage, e.to_string()))?;
        blobs.put(thumbnail, jpeg).await.map_err(io_error)?;
    }
    send_blob(
        blobs,
        thumbnail,
        "image/jpeg",
        &format!("{}-t{THUMBNAIL_SIDE}", image.sha256),
        &headers,
        &[],
    )
    .await
}

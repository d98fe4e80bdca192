//! Pictures for people: a photo with its detections drawn, a chain's occurrences side by side
//! with their match lines, a verified photo pair with its inliers. The handlers check the
//! caller and the width; `crate::pictures` assembles and draws (each picture once for a given
//! content, within a deadline), and the picture is sent from the cache.

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::Response;
use serde::Deserialize;
use utoipa::IntoParams;

use super::assets::visible;
use super::auth::{scope, Authorized};
use super::chains::{chain_not_found, visible_chain};
use super::extract::{ApiPath, ApiQuery};
use super::files::send_blob;
use super::images::{io_error, visible_image};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::pictures::{self, Picture, PictureError};
use crate::render::cache::CacheError;
use crate::render::{self, Encoding};

/// Width of a chain's thumbnail unless `width` says otherwise.
const THUMBNAIL_WIDTH: u32 = 200;

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PictureQuery {
    /// Width of the picture in pixels (default: the photo's own width for overlays, the natural
    /// layout width for views, which are only ever shrunk). At most `limits.max_render_width`.
    #[param(minimum = 16, maximum = 4096)]
    pub width: Option<u32>,
}

fn width(state: &AppState, q: &PictureQuery) -> ApiResult<Option<u32>> {
    let max = state.app.config.limits.max_render_width;
    match q.width {
        Some(w) if !(16..=max).contains(&w) => Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("`width` must be between 16 and {max}"),
        )),
        w => Ok(w),
    }
}

/// The picture, sent from the cache; `not_found` answers for a picture with nothing to draw.
async fn send(
    state: &AppState,
    headers: &HeaderMap,
    drawn: Result<Picture, PictureError>,
    not_found: impl FnOnce() -> ApiError,
) -> ApiResult<Response> {
    let picture = drawn.map_err(|e| match e {
        PictureError::NotFound => not_found(),
        PictureError::Drawing(CacheError::Timeout(secs)) => ApiError::new(
            ErrorCode::RenderTimeout,
            format!("the picture was not drawn within {secs} s; ask again later"),
        )
        .retry_after(5),
        PictureError::Drawing(CacheError::Render(render::RenderError::Photo(m))) => {
            ApiError::new(ErrorCode::UndecodableImage, m)
        }
        PictureError::Drawing(CacheError::Store(e)) => io_error(e),
        PictureError::Store(e) => e.into(),
        other => ApiError::internal(other),
    })?;
    send_blob(
        state.app.blobs.as_ref(),
        picture.blob(),
        picture.encoding.mime(),
        &picture.etag(),
        headers,
        &[],
    )
    .await
}

async fn overlay(
    state: AppState,
    caller: super::auth::Caller,
    id: i64,
    q: PictureQuery,
    headers: HeaderMap,
    encoding: Encoding,
) -> ApiResult<Response> {
    let w = width(&state, &q)?;
    let image = visible_image(&state, &caller, id).await?;
    let drawn = pictures::overlay(&state.app, &state.requests, &image, w, encoding).await;
    send(&state, &headers, drawn, || {
        ApiError::internal("an overlay always has a photo to draw")
    })
    .await
}

/// A photo with its detections drawn (PNG)
///
/// Outlines and fills per class, each detection numbered, with a legend strip below the photo.
#[utoipa::path(get, path = "/v1/images/{image_id}/overlay.png", tag = "pictures",
    params(("image_id" = i64, Path, description = "Image id"), PictureQuery),
    responses((status = 200, description = "The photo with its detections drawn: per-class colours, outlines and translucent fills, each detection numbered beside one of its ends where no detection lies; below the photo, a legend strip lists each number with its class, score and crack length (the photo keeps its coordinates: the strip only adds rows at the bottom)", content_type = "image/png", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn image_overlay_png(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<PictureQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    overlay(state, caller, id, q, headers, Encoding::Png).await
}

/// A photo with its detections drawn (JPEG)
///
/// The same overlay as the PNG, smaller.
#[utoipa::path(get, path = "/v1/images/{image_id}/overlay.jpg", tag = "pictures",
    params(("image_id" = i64, Path, description = "Image id"), PictureQuery),
    responses((status = 200, description = "The same overlay as a JPEG", content_type = "image/jpeg", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn image_overlay_jpg(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<PictureQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    overlay(state, caller, id, q, headers, Encoding::Jpeg).await
}

/// A defect across its photos (PNG)
///
/// The chain's occurrences side by side, oldest survey first, with the keypoint matches that joined them.
#[utoipa::path(get, path = "/v1/chains/{chain_id}/view.png", tag = "pictures",
    params(("chain_id" = i64, Path, description = "Chain id"), PictureQuery),
    responses((status = 200, description = "The defect in every photo it appears in: crops side by side (oldest survey first), the defect outlined, lines joining the keypoint matches that voted, captions with survey date and file name", content_type = "image/png", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn chain_view(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<PictureQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let w = width(&state, &q)?;
    let chain = visible_chain(&state, &caller, id).await?;
    let drawn = pictures::chain_view(&state.app, &state.requests, &chain, w).await;
    send(&state, &headers, drawn, || chain_not_found(id)).await
}

/// A defect's thumbnail (JPEG)
///
/// Its largest occurrence, the photo cropped around it.
#[utoipa::path(get, path = "/v1/chains/{chain_id}/thumbnail.jpg", tag = "pictures",
    params(("chain_id" = i64, Path, description = "Chain id"), PictureQuery),
    responses((status = 200, description = "The chain's representative occurrence (its largest): its photo cropped around the defect, the defect outlined; a square 200 px wide unless `width` says otherwise", content_type = "image/jpeg", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn chain_thumbnail(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<PictureQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let side = width(&state, &q)?.unwrap_or(THUMBNAIL_WIDTH);
    visible_chain(&state, &caller, id).await?;
    let drawn = pictures::chain_thumbnail(&state.app, &state.requests, id, side).await;
    send(&state, &headers, drawn, || chain_not_found(id)).await
}

/// A matched photo pair (PNG)
///
/// The two photos side by side with their inlier matches.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/overlaps/{image_a}/{image_b}/view.png", tag = "pictures",
    params(("asset_id" = i64, Path, description = "Asset id"),
           ("image_a" = i64, Path, description = "Image drawn on the left"),
           ("image_b" = i64, Path, description = "Image drawn on the right"), PictureQuery),
    responses((status = 200, description = "The matched photo pair side by side with its inlier matches", content_type = "image/png", body = Vec<u8>)),
    security(("api_key" = ["assets.read"])))]
pub async fn overlap_view(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath((asset_id, a, b)): ApiPath<(i64, i64, i64)>,
    ApiQuery(q): ApiQuery<PictureQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let w = width(&state, &q)?;
    visible(&state, &caller, asset_id).await?;
    let drawn = pictures::overlap_view(&state.app, &state.requests, asset_id, (a, b), w).await;
    send(&state, &headers, drawn, || {
        ApiError::new(
            ErrorCode::OverlapNotFound,
            format!("images {a} and {b} of asset {asset_id} were not matched"),
        )
    })
    .await
}

//! Pictures for people: a photo with its detections drawn, a chain's occurrences side by side
//! with their match lines, a verified photo pair with its inliers. Each is drawn once for a
//! given content (the cache key hashes everything drawn), on its own bounded CPU pool, within
//! a deadline.

use std::collections::HashMap;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::Response;
use opencv::prelude::*;
use serde::Deserialize;
use utoipa::IntoParams;

use super::assets::visible;
use super::auth::{scope, Authorized};
use super::chains::{chain_not_found, visible_chain, AssetResults};
use super::extract::{ApiPath, ApiQuery};
use super::files::send_blob;
use super::images::{io_error, visible_image};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::render::cache::{self, CacheError};
use crate::render::{self, Cell, Drawn, Encoding, Link};
use crate::store::blobs::LocalFile;
use crate::store::{chains, detections, images, matches};
use trestle_core::coco::Mask;
use trestle_vision::geometry::{inverse, Mat3};

/// Occurrences drawn in one chain view at most; the heading counts the rest.
const MAX_CELLS: usize = 12;
/// Height of each photo in a pair view before `width` applies.
const PAIR_HEIGHT: i32 = 720;
/// Bumped whenever the drawing changes, so cached pictures are redrawn.
const STYLE: &str = "v2";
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
    let max = state.queue.config.limits.max_render_width;
    match q.width {
        Some(w) if !(16..=max).contains(&w) => Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("`width` must be between 16 and {max}"),
        )),
        w => Ok(w),
    }
}

/// Serves the cached picture of `parts` (everything drawn in it), drawing it first if needed
/// (`render::cache`).
async fn picture(
    state: &AppState,
    headers: &HeaderMap,
    parts: &[String],
    encoding: Encoding,
    photos: Vec<String>,
    draw: impl FnOnce(Vec<LocalFile>) -> Result<opencv::core::Mat, render::RenderError> + Send + 'static,
) -> ApiResult<Response> {
    let key = cache::ensure(&state.queue, &state.requests, parts, encoding, photos, draw)
        .await
        .map_err(|e| match e {
            CacheError::Timeout(secs) => ApiError::new(
                ErrorCode::RenderTimeout,
                format!("the picture was not drawn within {secs} s; ask again later"),
            )
            .retry_after(5),
            CacheError::Render(render::RenderError::Photo(m)) => {
                ApiError::new(ErrorCode::UndecodableImage, m)
            }
            CacheError::Store(e) => io_error(e),
            other => ApiError::internal(other),
        })?;
    let etag = format!("render-{key}");
    send_blob(
        state.queue.blobs.as_ref(),
        cache::blob(&key, encoding),
        encoding.mime(),
        &etag,
        headers,
        &[],
    )
    .await
}

fn mask_of(d: &detections::Detection) -> ApiResult<Mask> {
    Mask::from_rle([d.mask_height as u32, d.mask_width as u32], &d.rle).map_err(ApiError::internal)
}

/// A file name short enough for a chain view's caption: its end kept, where the photos of one
/// survey usually differ.
fn short_name(name: &str) -> String {
    const MAX: usize = 24;
    let chars: Vec<char> = name.chars().collect();
    if chars.len() <= MAX {
        name.to_string()
    } else {
        format!(
            "..{}",
            chars[chars.len() - (MAX - 2)..].iter().collect::<String>()
        )
    }
}

/// An occurrence's measured size for a caption: length (and widest width) in mm where a ruler
/// gave the scale, else the length in photo pixels.
fn measured_size(d: &super::detections::Detection) -> String {
    match (d.length_mm, d.max_width_mm) {
        (Some(l), Some(w)) => format!("length {l:.0} mm, widest {w:.1} mm"),
        (Some(l), None) => format!("length {l:.0} mm"),
        _ => format!("length {:.0} px, area {} px", d.length_px, d.area),
    }
}

fn detection_label(d: &detections::Detection) -> String {
    let mut label = d.class.clone();
    if let Some(s) = d.score {
        label.push_str(&format!(" {s:.2}"));
    }
    if d.length_px > 0.0 && !crate::jobs::NOT_DEFECTS.contains(&d.class.as_str()) {
        label.push_str(&format!(" L {:.0} px", d.length_px));
    }
    label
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
    let dets = detections::for_image(&state.queue.db, id).await?;
    let mut parts = vec![
        STYLE.into(),
        "overlay".into(),
        image.sha256.clone(),
        format!("{:?}", image.orientation),
        format!("{w:?}"),
    ];
    parts.extend(dets.iter().map(|d| format!("{}:{}", d.id, d.created_at)));
    let drawn = dets
        .iter()
        .map(|d| {
            Ok(Drawn {
                class: d.class.clone(),
                mask: mask_of(d)?,
                label: detection_label(d),
            })
        })
        .collect::<ApiResult<Vec<_>>>()?;
    let orientation = image.orientation.map(|o| o as u16);
    let max_pixels = state.queue.config.limits.max_pixels;
    let photos = vec![image.sha256.clone()];
    picture(&state, &headers, &parts, encoding, photos, move |files| {
        let photo = render::photo(files[0].path(), orientation, max_pixels)?;
        let width = w.map(|w| w.min(photo.cols() as u32 * 4));
        render::overlay(&photo, &drawn, width)
    })
    .await
}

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
    let not_found = || chain_not_found(id);
    let pool = &state.queue.db;
    let chain = visible_chain(&state, &caller, id).await?;
    let results = AssetResults::load(&state, chain.asset_id).await?;
    let occurrences = results.occurrences(id);
    let shown: Vec<_> = occurrences.iter().take(MAX_CELLS).collect();
    let more = occurrences.len() - shown.len();
    let links_rows = matches::within_chain(pool, id).await?;

    let mut parts = vec![
        STYLE.into(),
        "chain".into(),
        id.to_string(),
        format!("{w:?}"),
        occurrences.len().to_string(),
    ];
    let mut inputs = Vec::new();
    let mut photos = Vec::new();
    for o in &shown {
        let d = results
            .detections
            .get(&o.detection.id)
            .ok_or_else(not_found)?;
        let image = results.images.get(&o.image_id).ok_or_else(not_found)?;
        parts.push(format!(
            "{}:{}:{}:{}",
            d.id, d.created_at, image.sha256, o.captured_on
        ));
        photos.push(image.sha256.clone());
        inputs.push((
            image.orientation.map(|v| v as u16),
            mask_of(d)?,
            d.class.clone(),
            vec![
                format!("{}  {}", o.captured_on, short_name(&image.file_name)),
                measured_size(&o.detection),
            ],
        ));
    }
    // Each occurrence's nearest earlier occurrence of an earlier survey whose photo a
    // homography carries onto its own: its outline is drawn faintly on the later crop.
    let ids: Vec<i64> = shown.iter().map(|o| o.image_id).collect();
    let homographies: HashMap<(i64, i64), Mat3> = matches::verified_among(pool, &ids)
        .await?
        .into_iter()
        .filter_map(|(a, b, h)| Some(((a, b), serde_json::from_str(h.as_deref()?).ok()?)))
        .collect();
    let carry = |from: i64, to: i64| -> Option<Mat3> {
        if from < to {
            homographies.get(&(from, to)).copied()
        } else {
            homographies.get(&(to, from)).and_then(inverse)
        }
    };
    let earlier: Vec<Option<(usize, Mat3)>> = shown
        .iter()
        .enumerate()
        .map(|(i, o)| {
            (0..i).rev().find_map(|j| {
                let e = shown[j];
                (e.captured_on < o.captured_on)
                    .then(|| carry(e.image_id, o.image_id).map(|h| (j, h)))
                    .flatten()
            })
        })
        .collect();
    for (i, e) in earlier.iter().enumerate() {
        if let Some((j, h)) = e {
            parts.push(format!("carried {j}-{i}:{h:?}"));
        }
    }
    let position = |det: i64| shown.iter().position(|o| o.detection.id == det);
    let mut links = Vec::new();
    for m in &links_rows {
        parts.push(format!(
            "{}-{}:{}",
            m.detection_a, m.detection_b, m.created_at
        ));
        if let (Some(a), Some(b)) = (position(m.detection_a), position(m.detection_b)) {
            links.push(Link {
                a,
                b,
                votes: m.votes,
                points: m
                    .points
                    .as_deref()
                    .map(matches::decode_points)
                    .unwrap_or_default(),
            });
        }
    }
    let surveys = {
        let mut s: Vec<i64> = occurrences.iter().map(|o| o.survey_id).collect();
        s.sort_unstable();
        s.dedup();
        s.len()
    };
    let title = format!(
        "chain {id}: {}, {} occurrence{} in {} survey{}",
        chain.class,
        occurrences.len(),
        if occurrences.len() == 1 { "" } else { "s" },
        surveys,
        if surveys == 1 { "" } else { "s" }
    );
    let max_pixels = state.queue.config.limits.max_pixels;
    picture(
        &state,
        &headers,
        &parts,
        Encoding::Png,
        photos,
        move |files| {
            let mut cells = Vec::with_capacity(inputs.len());
            for (((orientation, mask, class, caption), earlier), file) in
                inputs.into_iter().zip(earlier).zip(files)
            {
                // Only the crop is kept: a dozen full drone photos would not fit in memory.
                let photo = render::photo(file.path(), orientation, max_pixels)?;
                cells.push(Cell::of_photo(&photo, mask, class, caption, earlier)?);
            }
            let (view, _) = render::chain_view(&title, &cells, &links, more)?;
            render::fit_width(view, w)
        },
    )
    .await
}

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
    let pool = &state.queue.db;
    visible_chain(&state, &caller, id).await?;
    // The largest occurrence only: not the whole asset's results, for every row of a table.
    let d = chains::largest_member(pool, id)
        .await?
        .ok_or_else(|| chain_not_found(id))?;
    let image = images::get(pool, d.image_id)
        .await?
        .ok_or_else(|| chain_not_found(id))?;
    let parts = [
        STYLE.into(),
        "chain-thumbnail".into(),
        side.to_string(),
        format!("{}:{}:{}", d.id, d.created_at, image.sha256),
    ];
    let orientation = image.orientation.map(|v| v as u16);
    let mask = mask_of(&d)?;
    let class = d.class.clone();
    let max_pixels = state.queue.config.limits.max_pixels;
    let photos = vec![image.sha256.clone()];
    picture(
        &state,
        &headers,
        &parts,
        Encoding::Jpeg,
        photos,
        move |files| {
            let photo = render::photo(files[0].path(), orientation, max_pixels)?;
            let cell = Cell::of_photo(&photo, mask, class, Vec::new(), None)?;
            render::thumbnail(&cell, side)
        },
    )
    .await
}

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
    let pool = &state.queue.db;
    let not_found = || {
        ApiError::new(
            ErrorCode::OverlapNotFound,
            format!("images {a} and {b} of asset {asset_id} were not matched"),
        )
    };
    let (Some(ia), Some(ib)) = (images::get(pool, a).await?, images::get(pool, b).await?) else {
        return Err(not_found());
    };
    if ia.asset_id != asset_id || ib.asset_id != asset_id {
        return Err(not_found());
    }
    let o = matches::overlap(pool, a, b).await?.ok_or_else(not_found)?;
    let stored = o
        .points
        .as_deref()
        .map(matches::decode_points)
        .unwrap_or_default();
    // Stored with image_a < image_b; drawn in the order asked for.
    let points = if a < b {
        stored
    } else {
        matches::swap_points(&stored)
    };
    let caption = if o.verified {
        format!(
            "images {a} | {b}: verified, {} inliers ({}), S {}",
            o.inliers,
            o.model.as_deref().unwrap_or("-"),
            o.s.map_or("-".into(), |s| format!("{s:.3}"))
        )
    } else {
        format!(
            "images {a} | {b}: not verified ({} tentative matches)",
            o.tentative
        )
    };
    let parts = vec![
        STYLE.into(),
        "pair".into(),
        ia.sha256.clone(),
        ib.sha256.clone(),
        format!("{a}:{b}:{}", o.created_at),
        format!("{w:?}"),
    ];
    let photos = vec![ia.sha256.clone(), ib.sha256.clone()];
    let (oa, ob) = (
        ia.orientation.map(|v| v as u16),
        ib.orientation.map(|v| v as u16),
    );
    let max_pixels = state.queue.config.limits.max_pixels;
    picture(
        &state,
        &headers,
        &parts,
        Encoding::Png,
        photos,
        move |files| {
            let photo_a = render::photo(files[0].path(), oa, max_pixels)?;
            let photo_b = render::photo(files[1].path(), ob, max_pixels)?;
            let height = PAIR_HEIGHT.min(photo_a.rows().max(photo_b.rows()));
            render::fit_width(
                render::pair_view(&photo_a, &photo_b, &points, &caption, height)?,
                w,
            )
        },
    )
    .await
}

//! `/v1/assets`: the structures under inspection, and their progress.

use axum::extract::State;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::auth::{scope, Authorized, Caller};
use super::dto::{double_option, list_type, paged, text, ts, PageQuery, TaskSummary};
use super::etag;
use super::extract::{ApiJson, ApiPath, ApiQuery};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::jobs::purge;
use crate::store::{assets, images, tasks};

#[derive(Debug, Serialize, ToSchema)]
pub struct Asset {
    pub id: i64,
    pub name: String,
    pub description: Option<String>,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
}

impl From<assets::Asset> for Asset {
    fn from(a: assets::Asset) -> Self {
        Self {
            id: a.id,
            name: a.name,
            description: a.description,
            created_at: ts(a.created_at),
            updated_at: ts(a.updated_at),
        }
    }
}

list_type!(AssetList, Asset);

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"name": "Bridge 17", "description": "Three-span concrete girder bridge, river crossing"}))]
pub struct CreateAsset {
    /// E.g. "Bridge 17, north pier".
    #[schema(
        pattern = r"^[^\x00-\x08\x0b-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x08\x0b-\x1f\x7f-\x9f]*$",
        max_length = 200
    )]
    pub name: String,
    #[schema(
        pattern = r"^[^\x00-\x08\x0b-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x08\x0b-\x1f\x7f-\x9f]*$",
        max_length = 4000
    )]
    pub description: Option<String>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"description": "Piers 2 and 3 re-inspected after the flood"}))]
pub struct UpdateAsset {
    #[schema(
        pattern = r"^[^\x00-\x08\x0b-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x08\x0b-\x1f\x7f-\x9f]*$",
        max_length = 200
    )]
    pub name: Option<String>,
    /// `null` clears it.
    #[serde(default, deserialize_with = "double_option")]
    #[schema(value_type = Option<String>, pattern = r"^[^\x00-\x08\x0b-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x08\x0b-\x1f\x7f-\x9f]*$", max_length = 4000)]
    pub description: Option<Option<String>>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Progress {
    pub asset_id: i64,
    pub images_total: i64,
    pub ingested: i64,
    pub detected: i64,
    pub indexed: i64,
    pub matched: i64,
    pub failed: i64,
    /// Tasks of this asset still enqueued or processing.
    pub tasks_pending: i64,
    /// True when no task of this asset is left to run, so its results reflect every photo.
    pub chains_up_to_date: bool,
}

const NAME_MAX: usize = 200;
const DESCRIPTION_MAX: usize = 4000;

fn not_found(id: i64) -> ApiError {
    ApiError::new(
        ErrorCode::AssetNotFound,
        format!("asset {id} does not exist"),
    )
}

/// The asset, if it exists and the caller may see it.
pub async fn visible(state: &AppState, caller: &Caller, id: i64) -> ApiResult<assets::Asset> {
    caller.check_asset(id, not_found(id))?;
    assets::get(&state.app.db, id)
        .await?
        .ok_or_else(|| not_found(id))
}

/// Create an asset
///
/// A structure under inspection: a bridge, a pier, a wall. Its surveys, photos, detections and chains hang under it.
#[utoipa::path(post, path = "/v1/assets", tag = "assets", request_body = CreateAsset,
    responses((status = 201, description = "The new asset", body = Asset)),
    security(("api_key" = ["assets.write"])))]
pub async fn create_asset(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiJson(body): ApiJson<CreateAsset>,
) -> ApiResult<(StatusCode, Json<Asset>)> {
    if caller.assets.is_some() {
        return Err(ApiError::new(
            ErrorCode::AssetRestricted,
            "a key restricted to listed assets cannot create assets",
        ));
    }
    let name = text("name", &body.name, NAME_MAX)?;
    let description = body
        .description
        .as_deref()
        .map(|d| text("description", d, DESCRIPTION_MAX))
        .transpose()?;
    let mut tx = state.app.db.write().await?;
    let asset = assets::create(&mut tx, &name, description.as_deref()).await?;
    tx.commit().await?;
    Ok((StatusCode::CREATED, Json(asset.into())))
}

/// List assets
///
/// The assets this key may see, oldest first, a page at a time.
#[utoipa::path(get, path = "/v1/assets", tag = "assets", params(PageQuery),
    responses((status = 200, description = "The assets this key may see", body = AssetList,
        headers(("Link" = String, description = "`<url>; rel=\"next\"`: the next page by cursor, when this page is full")))),
    security(("api_key" = ["assets.read"])))]
pub async fn list_assets(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiQuery(query): ApiQuery<PageQuery>,
) -> ApiResult<Response> {
    let page = query.page()?;
    let (rows, total) = assets::list(&state.app.db, caller.allowed_assets(), page).await?;
    let (count, last) = (rows.len(), rows.last().map(|a| a.id));
    let list = AssetList::new(rows.into_iter().map(Into::into).collect(), total, page);
    Ok(paged(list, "/v1/assets", page, count, last, &[]))
}

/// Get an asset
///
/// One asset: its name and description, with an ETag for `If-None-Match` and for a PATCH's
/// `If-Match`.
#[utoipa::path(get, path = "/v1/assets/{asset_id}", tag = "assets",
    params(("asset_id" = i64, Path, description = "Asset id"),
           ("If-None-Match" = Option<String>, Header, description = "An ETag the client holds: 304 if it is still current")),
    responses(
        (status = 200, body = Asset, headers(("ETag" = String, description = "The asset's version: send it as `If-Match` with a PATCH"))),
        (status = 304, description = "Not modified: `If-None-Match` holds the current ETag"),
    ),
    security(("api_key" = ["assets.read"])))]
pub async fn get_asset(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let asset: Asset = visible(&state, &caller, id).await?.into();
    let tag = etag::of_json(&asset);
    if etag::listed(headers.get(header::IF_NONE_MATCH), &tag) {
        return Ok((StatusCode::NOT_MODIFIED, [(header::ETAG, tag)]).into_response());
    }
    Ok(([(header::ETAG, tag)], Json(asset)).into_response())
}

/// Rename or describe an asset
///
/// Only the fields sent change; `description: null` clears it. With `If-Match`, only if the
/// asset is still the version of that ETag (412 otherwise: someone changed it meanwhile).
#[utoipa::path(patch, path = "/v1/assets/{asset_id}", tag = "assets", request_body = UpdateAsset,
    params(("asset_id" = i64, Path, description = "Asset id"),
           ("If-Match" = Option<String>, Header, description = "The ETag of the version this change is made to (from GET), or `*`")),
    responses(
        (status = 200, body = Asset, headers(("ETag" = String, description = "The new version"))),
        (status = 412, description = "`precondition_failed`: the asset changed since that ETag; nothing was changed", body = crate::error::ErrorBody),
    ),
    security(("api_key" = ["assets.write"])))]
pub async fn update_asset(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(id): ApiPath<i64>,
    headers: HeaderMap,
    ApiJson(body): ApiJson<UpdateAsset>,
) -> ApiResult<Response> {
    caller.check_asset(id, not_found(id))?;
    let name = body
        .name
        .as_deref()
        .map(|n| text("name", n, NAME_MAX))
        .transpose()?;
    let description = match &body.description {
        None => None,
        Some(None) => Some(None),
        Some(Some(d)) => Some(Some(text("description", d, DESCRIPTION_MAX)?)),
    };
    let mut tx = state.app.db.write().await?;
    // Compared inside the write: nothing can change the asset between the check and the change.
    if let Some(wanted) = headers.get(header::IF_MATCH) {
        let current: Asset = assets::get(&mut tx, id)
            .await?
            .ok_or_else(|| not_found(id))?
            .into();
        if !etag::listed(Some(wanted), &etag::of_json(&current)) {
            return Err(ApiError::new(
                ErrorCode::PreconditionFailed,
                format!("asset {id} changed since that ETag: GET it again"),
            ));
        }
    }
    let asset: Asset = assets::update(
        &mut tx,
        id,
        name.as_deref(),
        description.as_ref().map(|d| d.as_deref()),
    )
    .await?
    .ok_or_else(|| not_found(id))?
    .into();
    tx.commit().await?;
    let tag = etag::of_json(&asset);
    Ok(([(header::ETAG, tag)], Json(asset)).into_response())
}

/// Delete an asset
///
/// Its rows go at once, with everything under it; a `purge` task removes the files no other asset refers to.
#[utoipa::path(delete, path = "/v1/assets/{asset_id}", tag = "assets",
    params(("asset_id" = i64, Path, description = "Asset id")),
    responses((status = 202, description = "Deleted; the task removes its files", body = TaskSummary)),
    security(("api_key" = ["assets.write"])))]
pub async fn delete_asset(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<(StatusCode, Json<TaskSummary>)> {
    caller.check_asset(id, not_found(id))?;
    let task = purge::delete(&state.app, tasks::Owner::Asset(id))
        .await?
        .ok_or_else(|| not_found(id))?;
    Ok((StatusCode::ACCEPTED, Json((&task).into())))
}

/// How far an asset's work has come
///
/// Photos ingested, detected, indexed and matched, tasks pending, and whether its chains are up to date: poll this after an upload.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/progress", tag = "assets",
    params(("asset_id" = i64, Path, description = "Asset id")),
    responses((status = 200, body = Progress)),
    security(("api_key" = ["assets.read"])))]
pub async fn asset_progress(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Progress>> {
    visible(&state, &caller, id).await?;
    let p = images::progress(&state.app.db, id).await?;
    let pending = tasks::unfinished(&state.app.db, Some(id)).await?;
    Ok(Json(Progress {
        asset_id: id,
        images_total: p.images_total,
        ingested: p.ingested,
        detected: p.detected,
        indexed: p.indexed,
        matched: p.matched,
        failed: p.failed,
        tasks_pending: pending,
        chains_up_to_date: pending == 0,
    }))
}

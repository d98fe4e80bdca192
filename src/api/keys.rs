//! `/v1/keys`: API keys. A key is shown once, at creation; only its hash is stored.

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::auth::{scope, Authorized, Scope};
use super::dto::{text, ts, ts_opt};
use super::extract::{ApiJson, ApiPath};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::keys::{self, KeyError, KeyRequest};
use crate::store::keys as stored;

#[derive(Debug, Serialize, ToSchema)]
pub struct ApiKey {
    pub id: i64,
    pub name: String,
    /// The key's first characters, to recognise it.
    pub prefix: String,
    pub scopes: Vec<String>,
    /// The assets the key is restricted to; null: every asset.
    pub asset_ids: Option<Vec<i64>>,
    pub created_at: DateTime<Utc>,
    pub expires_at: Option<DateTime<Utc>>,
    pub revoked_at: Option<DateTime<Utc>>,
}

impl From<stored::ApiKey> for ApiKey {
    fn from(k: stored::ApiKey) -> Self {
        Self {
            id: k.id,
            scopes: k.scope_list(),
            asset_ids: k.asset_list(),
            name: k.name,
            prefix: k.prefix,
            created_at: ts(k.created_at),
            expires_at: ts_opt(k.expires_at),
            revoked_at: ts_opt(k.revoked_at),
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedKey {
    /// The secret: shown this once, never again.
    pub key: String,
    #[serde(flatten)]
    pub api_key: ApiKey,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct KeyList {
    pub items: Vec<ApiKey>,
    pub total: i64,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"name": "tablet 3, bridge 17", "scopes": ["images.upload", "assets.read"], "asset_ids": [17], "expires_at": "2026-12-31T23:59:59Z"}))]
pub struct CreateKey {
    /// E.g. "tablet 3, bridge 17".
    #[schema(
        pattern = r"^[^\x00-\x08\x0b-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x08\x0b-\x1f\x7f-\x9f]*$",
        max_length = 200
    )]
    pub name: String,
    /// At least one of `assets.read`, `assets.write`, `images.upload`, `tasks.read`, `tasks.cancel`, `keys.admin`, `*`.
    #[schema(min_items = 1)]
    pub scopes: Vec<Scope>,
    /// Restrict the key to these assets (a field tablet's key uploads to one bridge only).
    pub asset_ids: Option<Vec<i64>>,
    pub expires_at: Option<DateTime<Utc>>,
}

fn key_error(e: KeyError) -> ApiError {
    match e {
        KeyError::InvalidParameter(m) => ApiError::new(ErrorCode::InvalidParameter, m),
        KeyError::InsufficientScope(m) => ApiError::new(ErrorCode::InsufficientScope, m),
        KeyError::AssetRestricted(m) => ApiError::new(ErrorCode::AssetRestricted, m),
        e @ KeyError::AssetNotFound(_) => ApiError::new(ErrorCode::AssetNotFound, e.to_string()),
        e @ KeyError::NotFound(_) => ApiError::new(ErrorCode::KeyNotFound, e.to_string()),
        KeyError::Store(e) => e.into(),
    }
}

/// Create an API key
///
/// With scopes no wider than the caller's own, optionally restricted to some assets and given an expiry. The secret is in this answer only.
#[utoipa::path(post, path = "/v1/keys", tag = "keys", request_body = CreateKey,
    responses((status = 201, description = "The new key, with its secret shown once", body = CreatedKey)),
    security(("api_key" = ["keys.admin"])))]
pub async fn create_key(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::KeysAdmin>,
    ApiJson(body): ApiJson<CreateKey>,
) -> ApiResult<(StatusCode, Json<CreatedKey>)> {
    let ask = KeyRequest {
        name: text("name", &body.name, 200)?,
        scopes: body.scopes,
        asset_ids: body.asset_ids,
        expires_at: body.expires_at.map(|t| t.timestamp_millis()),
    };
    let (secret, key) = keys::create(&state.app.db, &caller, ask)
        .await
        .map_err(key_error)?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedKey {
            key: secret,
            api_key: key.into(),
        }),
    ))
}

/// List API keys
///
/// The keys this key manages, without their secrets.
#[utoipa::path(get, path = "/v1/keys", tag = "keys",
    responses((status = 200, description = "Keys this key manages, without their secrets", body = KeyList)),
    security(("api_key" = ["keys.admin"])))]
pub async fn list_keys(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::KeysAdmin>,
) -> ApiResult<Json<KeyList>> {
    let items: Vec<ApiKey> = keys::managed(&state.app.db, &caller)
        .await
        .map_err(key_error)?
        .into_iter()
        .map(Into::into)
        .collect();
    Ok(Json(KeyList {
        total: items.len() as i64,
        items,
    }))
}

/// Revoke an API key
///
/// It stops authenticating at once.
#[utoipa::path(delete, path = "/v1/keys/{key_id}", tag = "keys",
    params(("key_id" = i64, Path, description = "Key id")),
    responses((status = 204, description = "Revoked: the key no longer authenticates")),
    security(("api_key" = ["keys.admin"])))]
pub async fn delete_key(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::KeysAdmin>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    keys::revoke(&state.app.db, &caller, id)
        .await
        .map_err(key_error)?;
    Ok(StatusCode::NO_CONTENT)
}

//! `/v1/keys`: API keys. A key is shown once, at creation; only its hash is stored.

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::auth::{generate_key, hash_key, key_prefix, scope, Authorized, Caller, Scope};
use super::dto::{text, ts, ts_opt};
use super::extract::{ApiJson, ApiPath};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::{assets, keys, now_ms};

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

impl From<keys::ApiKey> for ApiKey {
    fn from(k: keys::ApiKey) -> Self {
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

fn not_found(id: i64) -> ApiError {
    ApiError::new(
        ErrorCode::KeyNotFound,
        format!("API key {id} does not exist"),
    )
}

/// A restricted admin manages only keys within its own assets.
fn manages(caller: &Caller, key: &keys::ApiKey) -> bool {
    match (&caller.assets, key.asset_list()) {
        (None, _) => true,
        (Some(_), None) => false,
        (Some(mine), Some(theirs)) => theirs.iter().all(|a| mine.contains(a)),
    }
}

#[utoipa::path(post, path = "/v1/keys", tag = "keys", request_body = CreateKey,
    responses((status = 201, description = "The new key, with its secret shown once", body = CreatedKey)),
    security(("api_key" = ["keys.admin"])))]
pub async fn create_key(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::KeysAdmin>,
    ApiJson(body): ApiJson<CreateKey>,
) -> ApiResult<(StatusCode, Json<CreatedKey>)> {
    let name = text("name", &body.name, 200)?;
    if body.scopes.is_empty() {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`scopes` must name at least one scope",
        ));
    }
    if let Some(scope) = body.scopes.iter().find(|s| !caller.has(**s)) {
        return Err(ApiError::new(
            ErrorCode::InsufficientScope,
            format!(
                "a key cannot grant `{}`, which it lacks itself",
                scope.as_str()
            ),
        ));
    }
    if body
        .expires_at
        .is_some_and(|t| t.timestamp_millis() <= now_ms())
    {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`expires_at` is in the past",
        ));
    }
    let asset_ids = match (&caller.assets, body.asset_ids) {
        (Some(_), None) => {
            return Err(ApiError::new(
                ErrorCode::AssetRestricted,
                "a restricted key can only create keys restricted to its assets",
            ));
        }
        (_, Some(ids)) if ids.is_empty() || ids.len() > 1000 => {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                "`asset_ids` must list 1 to 1000 assets",
            ));
        }
        (_, Some(mut ids)) => {
            ids.sort_unstable();
            ids.dedup();
            for id in &ids {
                if !caller.can_see(*id) || assets::get(&state.queue.db, *id).await?.is_none() {
                    return Err(ApiError::new(
                        ErrorCode::AssetNotFound,
                        format!("asset {id} does not exist"),
                    ));
                }
            }
            Some(ids)
        }
        (None, None) => None,
    };
    let secret = generate_key();
    let scopes: Vec<String> = body.scopes.iter().map(|s| s.as_str().to_string()).collect();
    let mut tx = state.queue.db.write().await?;
    let key = keys::create(
        &mut tx,
        &keys::NewKey {
            name: &name,
            prefix: &key_prefix(&secret),
            key_hash: &hash_key(&secret),
            scopes: &scopes,
            asset_ids: asset_ids.as_deref(),
            expires_at: body.expires_at.map(|t| t.timestamp_millis()),
        },
    )
    .await?;
    tx.commit().await?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedKey {
            key: secret,
            api_key: key.into(),
        }),
    ))
}

#[utoipa::path(get, path = "/v1/keys", tag = "keys",
    responses((status = 200, description = "Keys this key manages, without their secrets", body = KeyList)),
    security(("api_key" = ["keys.admin"])))]
pub async fn list_keys(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::KeysAdmin>,
) -> ApiResult<Json<KeyList>> {
    let items: Vec<ApiKey> = keys::list(&state.queue.db)
        .await?
        .into_iter()
        .filter(|k| manages(&caller, k))
        .map(Into::into)
        .collect();
    Ok(Json(KeyList {
        total: items.len() as i64,
        items,
    }))
}

#[utoipa::path(delete, path = "/v1/keys/{key_id}", tag = "keys",
    params(("key_id" = i64, Path, description = "Key id")),
    responses((status = 204, description = "Revoked: the key no longer authenticates")),
    security(("api_key" = ["keys.admin"])))]
pub async fn delete_key(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::KeysAdmin>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    let key = keys::get(&state.queue.db, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    if !manages(&caller, &key) {
        return Err(not_found(id));
    }
    let mut tx = state.queue.db.write().await?;
    keys::revoke(&mut tx, id).await?;
    tx.commit().await?;
    Ok(StatusCode::NO_CONTENT)
}

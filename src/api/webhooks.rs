//! `/v1/webhooks`: be called when something changes. Each event of the stream
//! (`GET /v1/events`) that a webhook takes is POSTed to its URL from the durable queue,
//! signed, retried with backoff, and every attempt is logged (`jobs::deliver`).

use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use chrono::{DateTime, Utc};
use rand::RngCore;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::assets::visible;
use super::auth::{scope, Authorized, Caller};
use super::dto::ts;
use super::extract::{ApiJson, ApiPath};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::events;
use crate::store::webhooks::{self, NewWebhook, Webhook as Stored};

/// The kinds of event a webhook may take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum EventKind {
    Task,
    Survey,
    Asset,
}

impl EventKind {
    fn as_str(self) -> &'static str {
        match self {
            EventKind::Task => "task",
            EventKind::Survey => "survey",
            EventKind::Asset => "asset",
        }
    }
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"url": "https://assets.example.org/hooks/trestle", "asset_id": 17, "events": ["asset", "task"]}))]
pub struct CreateWebhook {
    /// Where each event is POSTed: `http://` or `https://`.
    #[schema(max_length = 2000)]
    pub url: String,
    /// Only this asset's events (a key restricted to assets must name one of them).
    pub asset_id: Option<i64>,
    /// Only these kinds of event; all when absent.
    #[schema(min_items = 1)]
    pub events: Option<Vec<EventKind>>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Webhook {
    pub id: i64,
    pub url: String,
    pub asset_id: Option<i64>,
    pub events: Option<Vec<String>>,
    pub created_at: DateTime<Utc>,
}

impl From<Stored> for Webhook {
    fn from(w: Stored) -> Self {
        Self {
            id: w.id,
            events: w.kind_list(),
            url: w.url,
            asset_id: w.asset_id,
            created_at: ts(w.created_at),
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedWebhook {
    /// The signing secret: shown this once. Each delivery carries `trestle-signature:
    /// t=<unix seconds>,v1=<hex HMAC-SHA256 of "<t>.<body>" under this secret>`.
    pub secret: String,
    #[serde(flatten)]
    pub webhook: Webhook,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct WebhookList {
    pub items: Vec<Webhook>,
    pub total: i64,
}

/// One attempt to deliver one event.
#[derive(Debug, Serialize, ToSchema)]
pub struct Delivery {
    pub event_id: i64,
    /// 1 for the first try.
    pub attempt: i64,
    /// The receiver's HTTP status; null when it could not be reached.
    pub status: Option<i64>,
    pub error: Option<String>,
    pub duration_ms: i64,
    pub at: DateTime<Utc>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct DeliveryList {
    pub items: Vec<Delivery>,
}

fn not_found(id: i64) -> ApiError {
    ApiError::new(
        ErrorCode::WebhookNotFound,
        format!("webhook {id} does not exist"),
    )
}

/// A restricted key sees the webhooks of its assets and its own.
fn sees(caller: &Caller, w: &Stored) -> bool {
    match (&caller.assets, w.asset_id) {
        (None, _) => true,
        (Some(mine), Some(asset)) => mine.contains(&asset),
        (Some(_), None) => w.key_id == caller.key_id,
    }
}

async fn visible_webhook(state: &AppState, caller: &Caller, id: i64) -> ApiResult<Stored> {
    let w = webhooks::get(&state.app.db, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    if !sees(caller, &w) {
        return Err(not_found(id));
    }
    Ok(w)
}

fn checked_url(url: &str) -> ApiResult<String> {
    let url = url.trim();
    let uri: Option<axum::http::Uri> = url.parse().ok();
    let ok = url.len() <= 2000
        && uri.as_ref().is_some_and(|u| {
            matches!(u.scheme_str(), Some("http") | Some("https"))
                && u.host().is_some_and(|h| !h.is_empty())
        });
    if !ok {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`url` must be an http:// or https:// URL with a host, at most 2000 characters",
        ));
    }
    Ok(url.to_string())
}

/// Register a webhook
///
/// From now on, every event of `GET /v1/events` that it takes is POSTed to `url` as
/// `{"id", "event", "data", "created_at"}`, signed (`trestle-signature`), with `trestle-event-id`.
/// A 2xx answer within 10 s delivers it; anything else is retried with the queue's doubling
/// backoff up to `queue.max_attempts` tries. Events are delivered each on its own: their ids
/// order them.
#[utoipa::path(post, path = "/v1/webhooks", tag = "events", request_body = CreateWebhook,
    responses((status = 201, description = "Registered; its secret shown this once", body = CreatedWebhook)),
    security(("api_key" = ["assets.write"])))]
pub async fn create_webhook(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiJson(body): ApiJson<CreateWebhook>,
) -> ApiResult<(StatusCode, Json<CreatedWebhook>)> {
    let url = checked_url(&body.url)?;
    match body.asset_id {
        Some(asset) => {
            visible(&state, &caller, asset).await?;
        }
        None if caller.assets.is_some() => {
            return Err(ApiError::new(
                ErrorCode::AssetRestricted,
                "a key restricted to listed assets must give the webhook one of them (`asset_id`)",
            ));
        }
        None => {}
    }
    if body.events.as_ref().is_some_and(Vec::is_empty) {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`events` must name at least one kind, or be left out for all",
        ));
    }
    let kinds: Option<Vec<String>> = body
        .events
        .map(|k| k.iter().map(|k| k.as_str().to_string()).collect());
    let mut bytes = [0u8; 32];
    rand::thread_rng().fill_bytes(&mut bytes);
    let secret = format!("whsec_{}", hex::encode(bytes));
    let db = &state.app.db;
    let hook = webhooks::create(
        db,
        &NewWebhook {
            key_id: caller.key_id,
            url: &url,
            secret: &secret,
            asset_id: body.asset_id,
            kinds: kinds.as_deref(),
            cursor: events::last_id(db).await?,
        },
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedWebhook {
            secret,
            webhook: hook.into(),
        }),
    ))
}

/// List webhooks
///
/// The webhooks this key may see (a restricted key: those of its assets, and its own), without
/// their secrets.
#[utoipa::path(get, path = "/v1/webhooks", tag = "events",
    responses((status = 200, body = WebhookList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_webhooks(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
) -> ApiResult<Json<WebhookList>> {
    let items: Vec<Webhook> = webhooks::list(&state.app.db)
        .await?
        .into_iter()
        .filter(|w| sees(&caller, w))
        .map(Into::into)
        .collect();
    Ok(Json(WebhookList {
        total: items.len() as i64,
        items,
    }))
}

/// Delete a webhook
///
/// No more deliveries are made to it, including those still queued.
#[utoipa::path(delete, path = "/v1/webhooks/{webhook_id}", tag = "events",
    params(("webhook_id" = i64, Path, description = "Webhook id")),
    responses((status = 204, description = "Deleted")),
    security(("api_key" = ["assets.write"])))]
pub async fn delete_webhook(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<StatusCode> {
    visible_webhook(&state, &caller, id).await?;
    webhooks::delete(&state.app.db, id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// A webhook's delivery log
///
/// Its latest 100 attempts, newest first: each event, the try, the receiver's status or why it
/// could not be reached, and how long it took.
#[utoipa::path(get, path = "/v1/webhooks/{webhook_id}/deliveries", tag = "events",
    params(("webhook_id" = i64, Path, description = "Webhook id")),
    responses((status = 200, body = DeliveryList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_deliveries(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<DeliveryList>> {
    visible_webhook(&state, &caller, id).await?;
    let items = webhooks::deliveries(&state.app.db, id, 100)
        .await?
        .into_iter()
        .map(|d| Delivery {
            event_id: d.event_id,
            attempt: d.attempt,
            status: d.status,
            error: d.error,
            duration_ms: d.duration_ms,
            at: ts(d.created_at),
        })
        .collect();
    Ok(Json(DeliveryList { items }))
}

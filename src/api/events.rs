//! `GET /v1/events`: what changes, as it happens, as Server-Sent Events: each task's status,
//! surveys and assets created, changed or deleted, and `asset` `quiet` when an asset's work is
//! all done (its chains up to date). Scoped by the key's assets; resumable with
//! `Last-Event-ID` (or `after`), since the events are kept (`events.keep_hours`).

use std::collections::VecDeque;
use std::convert::Infallible;
use std::time::Duration;

use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::stream::{self, Stream};
use serde::Deserialize;
use utoipa::IntoParams;

use super::auth::{scope, Authorized};
use super::extract::ApiQuery;
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::events;

/// Events read from the log at a time.
const BATCH: i64 = 500;

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct EventQuery {
    /// Only this asset's events.
    pub asset: Option<i64>,
    /// Start after this event id (as `Last-Event-ID` does; the header wins). Without either,
    /// the stream starts with the next change.
    #[param(minimum = 0)]
    pub after: Option<i64>,
}

/// Where to start: `Last-Event-ID`, else `after`, else the newest event.
fn cursor(headers: &HeaderMap, q: &EventQuery) -> ApiResult<Option<i64>> {
    let header = match headers.get("last-event-id") {
        None => None,
        Some(v) => Some(
            v.to_str()
                .ok()
                .and_then(|s| s.trim().parse::<i64>().ok())
                .filter(|id| *id >= 0)
                .ok_or_else(|| {
                    ApiError::new(
                        ErrorCode::InvalidParameter,
                        "`Last-Event-ID` must be an event id (a number)",
                    )
                })?,
        ),
    };
    if q.after.is_some_and(|a| a < 0) {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            "`after` must be an event id",
        ));
    }
    Ok(header.or(q.after))
}

struct Reading {
    state: AppState,
    last: i64,
    asset: Option<i64>,
    allowed: Option<Vec<i64>>,
    ready: VecDeque<events::Event>,
    poll: Duration,
}

fn stream_of(reading: Reading) -> impl Stream<Item = Result<SseEvent, Infallible>> {
    stream::unfold(reading, |mut r| async move {
        loop {
            if let Some(e) = r.ready.pop_front() {
                r.last = e.id;
                let event = SseEvent::default()
                    .id(e.id.to_string())
                    .event(e.kind)
                    .data(e.data);
                return Some((Ok(event), r));
            }
            // A server shutting down ends its streams: the client reconnects elsewhere with
            // its Last-Event-ID.
            if r.state.is_shutting_down() {
                return None;
            }
            match events::after(
                &r.state.app.db,
                r.last,
                r.asset,
                r.allowed.as_deref(),
                BATCH,
            )
            .await
            {
                Ok(batch) if !batch.is_empty() => r.ready.extend(batch),
                Ok(_) => tokio::time::sleep(r.poll).await,
                Err(e) => {
                    tracing::warn!(error = %e, "reading events");
                    tokio::time::sleep(r.poll * 4).await;
                }
            }
        }
    })
}

/// Stream changes (Server-Sent Events)
///
/// Each change as an SSE event: `event:` is `task`, `survey` or `asset`, `data:` a JSON object
/// (a task's `task_id`, `kind`, `status`, `asset_id`, `survey_id`, `image_id`, `attempts`,
/// `error`; a survey's or asset's `change`: `created`, `updated`, `deleted`, or `quiet` when
/// the asset's work is all done and its chains are up to date), `id:` the event's id. Send the
/// last id back as `Last-Event-ID` to resume where the stream broke off.
#[utoipa::path(get, path = "/v1/events", tag = "events",
    params(EventQuery,
           ("Last-Event-ID" = Option<String>, Header, description = "Resume after this event id")),
    responses((status = 200, description = "A stream of events, kept open (a comment every 15 s keeps it alive)", content_type = "text/event-stream", body = String)),
    security(("api_key" = ["assets.read"])))]
pub async fn stream_events(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiQuery(q): ApiQuery<EventQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    if let Some(asset) = q.asset {
        super::assets::visible(&state, &caller, asset).await?;
    }
    let last = match cursor(&headers, &q)? {
        Some(id) => id,
        None => events::last_id(&state.app.db).await?,
    };
    let poll = Duration::from_millis(state.app.config.events.poll_ms.max(10));
    let reading = Reading {
        last,
        asset: q.asset,
        allowed: caller.assets.clone(),
        ready: VecDeque::new(),
        poll,
        state,
    };
    Ok(Sse::new(stream_of(reading))
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
        .into_response())
}

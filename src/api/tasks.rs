//! `/v1/tasks`: the queue's work, as users see it.

use axum::extract::State;
use axum::response::{IntoResponse, Response};
use axum::Json;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::auth::{scope, Authorized, Caller};
use super::dto::{list_type, paged, ts, ts_opt};
use super::extract::{ApiPath, ApiQuery};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::tasks::{self, CancelOutcome, TaskFilter};

#[derive(Debug, Serialize, ToSchema)]
pub struct Task {
    pub task_id: i64,
    /// `ingest`, `detect`, `index`, `match`, `match_pairs`, `chains`, `close_graph` or `purge`
    pub kind: String,
    /// `enqueued | processing | succeeded | failed | canceled`
    pub status: String,
    pub asset_id: Option<i64>,
    pub survey_id: Option<i64>,
    pub image_id: Option<i64>,
    pub attempts: i64,
    pub max_attempts: i64,
    /// The last attempt's error.
    pub error: Option<String>,
    pub cancel_requested: bool,
    pub enqueued_at: DateTime<Utc>,
    pub started_at: Option<DateTime<Utc>>,
    pub finished_at: Option<DateTime<Utc>>,
    /// Milliseconds from the last start to the finish.
    pub duration_ms: Option<i64>,
}

impl From<tasks::Task> for Task {
    fn from(t: tasks::Task) -> Self {
        let duration_ms = match (t.started_at, t.finished_at) {
            (Some(s), Some(f)) => Some((f - s).max(0)),
            _ => None,
        };
        Self {
            task_id: t.id,
            kind: t.kind,
            status: t.status,
            asset_id: t.asset_id,
            survey_id: t.survey_id,
            image_id: t.image_id,
            attempts: t.attempts,
            max_attempts: t.max_attempts,
            error: t.error,
            cancel_requested: t.cancel_requested,
            enqueued_at: ts(t.enqueued_at),
            started_at: ts_opt(t.started_at),
            finished_at: ts_opt(t.finished_at),
            duration_ms,
        }
    }
}

list_type!(TaskList, Task);

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TaskQuery {
    /// `enqueued | processing | succeeded | failed | canceled`
    #[param(pattern = "^(enqueued|processing|succeeded|failed|canceled)$")]
    pub status: Option<String>,
    pub kind: Option<String>,
    #[param(rename = "asset")]
    #[serde(rename = "asset")]
    pub asset: Option<i64>,
    pub image: Option<i64>,
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    #[param(minimum = 0, maximum = 2147483647)]
    pub offset: Option<i64>,
    /// The page after this task (a cursor: tasks older than it, newest first). A list that
    /// grows while it is read is paged without repeats or gaps this way; the answer's
    /// `Link: <…>; rel="next"` holds the next page's URL. Not with `offset`.
    #[param(minimum = 1)]
    pub after: Option<i64>,
}

fn not_found(id: i64) -> ApiError {
    ApiError::new(ErrorCode::TaskNotFound, format!("task {id} does not exist"))
}

/// Tasks without an asset are visible to unrestricted keys only.
fn check_task(caller: &Caller, task: &tasks::Task) -> ApiResult<()> {
    match task.asset_id {
        Some(asset) => caller.check_asset(asset, not_found(task.id)),
        None if caller.assets.is_none() => Ok(()),
        None => Err(not_found(task.id)),
    }
}

/// List tasks
///
/// Queued and finished work, newest first, filtered by asset, status or kind.
#[utoipa::path(get, path = "/v1/tasks", tag = "tasks", params(TaskQuery),
    responses((status = 200, body = TaskList,
        headers(("Link" = String, description = "`<url>; rel=\"next\"`: the next page by cursor, when this page is full")))),
    security(("api_key" = ["tasks.read"])))]
pub async fn list_tasks(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::TasksRead>,
    ApiQuery(query): ApiQuery<TaskQuery>,
) -> ApiResult<Response> {
    let page = super::dto::PageQuery {
        limit: query.limit,
        offset: query.offset,
        after: query.after,
    }
    .page()?;
    if let Some(status) = &query.status {
        if !tasks::STATUSES.contains(&status.as_str()) {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                format!("`status` must be one of {}", tasks::STATUSES.join(", ")),
            ));
        }
    }
    let filter = TaskFilter {
        status: query.status,
        kind: query.kind,
        asset_id: query.asset,
        image_id: query.image,
    };
    if filter.asset_id.is_some_and(|a| !caller.can_see(a)) {
        return Ok(Json(TaskList::new(vec![], 0, page)).into_response());
    }
    let (rows, total) = tasks::list(&state.app.db, &filter, caller.allowed_assets(), page).await?;
    let last = rows.last().map(|t| t.id);
    let count = rows.len();
    let list = TaskList::new(rows.into_iter().map(Into::into).collect(), total, page);
    // A full page has a next one by cursor: the same filters, after its last task.
    let filters: Vec<(&str, String)> = [
        ("status", filter.status.clone()),
        ("kind", filter.kind.clone()),
        ("asset", filter.asset_id.map(|a| a.to_string())),
        ("image", filter.image_id.map(|i| i.to_string())),
    ]
    .into_iter()
    .filter_map(|(name, value)| value.map(|v| (name, v)))
    .collect();
    Ok(paged(list, "/v1/tasks", page, count, last, &filters))
}

/// Get a task
///
/// Its kind, status, attempts, timings and last error.
#[utoipa::path(get, path = "/v1/tasks/{task_id}", tag = "tasks",
    params(("task_id" = i64, Path, description = "Task id")),
    responses((status = 200, body = Task)),
    security(("api_key" = ["tasks.read"])))]
pub async fn get_task(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::TasksRead>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Task>> {
    let task = tasks::get(&state.app.db, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    check_task(&caller, &task)?;
    Ok(Json(task.into()))
}

/// Cancel a task
///
/// An enqueued task is canceled at once, a running one at its next heartbeat; a finished one answers 409.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/cancel", tag = "tasks",
    params(("task_id" = i64, Path, description = "Task id")),
    responses(
        (status = 200, description = "Canceled, or (if it is running) asked to stop", body = Task),
        (status = 409, description = "The task has already finished", body = crate::error::ErrorBody),
    ),
    security(("api_key" = ["tasks.cancel"])))]
pub async fn cancel_task(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::TasksCancel>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Task>> {
    let task = tasks::get(&state.app.db, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    check_task(&caller, &task)?;
    let mut tx = state.app.db.write().await?;
    let outcome = tasks::cancel(&mut tx, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    if outcome == CancelOutcome::Finished {
        tx.rollback().await?;
        return Err(ApiError::new(
            ErrorCode::TaskNotCancelable,
            format!("task {id} has already finished ({})", task.status),
        ));
    }
    let task = tasks::get(&mut tx, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    tx.commit().await?;
    Ok(Json(task.into()))
}

//! Shapes shared by several resources: pages, task summaries, times, validation.

use chrono::{DateTime, Utc};
use serde::{Deserialize, Deserializer, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::tasks::Task;
use crate::store::Page;

pub fn ts(ms: i64) -> DateTime<Utc> {
    DateTime::from_timestamp_millis(ms).unwrap_or_default()
}

pub fn ts_opt(ms: Option<i64>) -> Option<DateTime<Utc>> {
    ms.map(ts)
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PageQuery {
    /// Rows per page, 1..=1000 (default 50).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Rows to skip (default 0).
    #[param(minimum = 0, maximum = 2147483647)]
    pub offset: Option<i64>,
    /// The page after this row: the id of the last item of the page before (a cursor). A list
    /// that grows or shrinks while it is read is paged this way without repeats or gaps; a
    /// full page's answer names the next one in `Link: <…>; rel="next"`. Not with `offset`.
    #[param(minimum = 1)]
    pub after: Option<i64>,
}

impl PageQuery {
    pub fn page(&self) -> ApiResult<Page> {
        let limit = self.limit.unwrap_or(50);
        let offset = self.offset.unwrap_or(0);
        if self.after.is_some() && self.offset.is_some() {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                "`after` and `offset` cannot be used together",
            ));
        }
        if self.after.is_some_and(|a| a < 1) {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                "`after` must be the id of a listed item",
            ));
        }
        if !(1..=1000).contains(&limit) {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                "`limit` must be between 1 and 1000",
            ));
        }
        if !(0..=i64::from(i32::MAX)).contains(&offset) {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                "`offset` must be between 0 and 2147483647",
            ));
        }
        Ok(Page {
            limit,
            offset,
            after: self.after,
        })
    }
}

/// The answer to a page of a list paged by cursor: the list, with `Link: <…>; rel="next"` when
/// the page is full, naming the page after its last item (`last`) with the same `filters`.
pub fn paged<T: Serialize>(
    body: T,
    path: &str,
    page: Page,
    rows: usize,
    last: Option<i64>,
    filters: &[(&str, String)],
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let list = axum::Json(body);
    let Some(last) = last.filter(|_| rows as i64 == page.limit) else {
        return list.into_response();
    };
    let mut q = vec![format!("after={last}"), format!("limit={}", page.limit)];
    q.extend(
        filters
            .iter()
            .map(|(name, value)| format!("{name}={}", percent_encoded(value))),
    );
    let link = format!("<{path}?{}>; rel=\"next\"", q.join("&"));
    ([(axum::http::header::LINK, link)], list).into_response()
}

/// A query value as a URL carries it: unreserved characters as they are, the rest as `%XX`.
fn percent_encoded(value: &str) -> String {
    value
        .bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// A list response: `items` of this page, out of `total`.
macro_rules! list_type {
    ($name:ident, $item:ty) => {
        #[derive(Debug, serde::Serialize, utoipa::ToSchema)]
        pub struct $name {
            pub items: Vec<$item>,
            pub total: i64,
            pub limit: i64,
            pub offset: i64,
        }

        impl $name {
            pub fn new(items: Vec<$item>, total: i64, page: crate::store::Page) -> Self {
                Self {
                    items,
                    total,
                    limit: page.limit,
                    offset: page.offset,
                }
            }
        }
    };
}
pub(crate) use list_type;

/// Returned with 202 by every request that leaves work to the queue.
#[derive(Debug, Serialize, ToSchema)]
pub struct TaskSummary {
    pub task_id: i64,
    pub kind: String,
    pub status: String,
    pub enqueued_at: DateTime<Utc>,
}

impl From<&Task> for TaskSummary {
    fn from(t: &Task) -> Self {
        Self {
            task_id: t.id,
            kind: t.kind.clone(),
            status: t.status.clone(),
            enqueued_at: ts(t.enqueued_at),
        }
    }
}

/// A required, trimmed, printable text of at most `max` characters.
pub fn text(field: &str, value: &str, max: usize) -> ApiResult<String> {
    let value = value.trim();
    if value.is_empty() {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("`{field}` must not be empty"),
        ));
    }
    if value.chars().count() > max {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("`{field}` is longer than {max} characters"),
        ));
    }
    if value
        .chars()
        .any(|c| c.is_control() && c != '\n' && c != '\t')
    {
        return Err(ApiError::new(
            ErrorCode::InvalidParameter,
            format!("`{field}` contains control characters"),
        ));
    }
    Ok(value.to_string())
}

/// Tells "absent" (None) from "null" (Some(None)) in a PATCH body.
pub fn double_option<'de, D, T>(deserializer: D) -> Result<Option<Option<T>>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    Option::<T>::deserialize(deserializer).map(Some)
}

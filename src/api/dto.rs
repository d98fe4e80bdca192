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
}

impl PageQuery {
    pub fn page(&self) -> ApiResult<Page> {
        let limit = self.limit.unwrap_or(50);
        let offset = self.offset.unwrap_or(0);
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
        Ok(Page { limit, offset })
    }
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

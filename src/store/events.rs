//! The event log (`GET /v1/events`): written by the database's triggers in the transaction of
//! each change (migration `events`), read here in order of id.

use sqlx::FromRow;

use super::{Db, StoreError};

#[derive(Debug, Clone, FromRow)]
pub struct Event {
    pub id: i64,
    pub asset_id: Option<i64>,
    /// `task`, `survey` or `asset`.
    pub kind: String,
    /// The change, a JSON object.
    pub data: String,
    pub created_at: i64,
}

/// Up to `limit` events after `after`, oldest first: of `asset` if given, and only of the
/// assets in `allowed` if given (events of no asset are for unrestricted readers only).
pub async fn after(
    db: &Db,
    after: i64,
    asset: Option<i64>,
    allowed: Option<&[i64]>,
    limit: i64,
) -> Result<Vec<Event>, StoreError> {
    let scope = super::assets::scope_json(allowed);
    Ok(sqlx::query_as(
        "SELECT * FROM events WHERE id > ?1 AND (?2 IS NULL OR asset_id = ?2)
           AND (?3 IS NULL OR asset_id IN (SELECT CAST(value AS BIGINT) FROM json_each(?3)))
         ORDER BY id LIMIT ?4",
    )
    .bind(after)
    .bind(asset)
    .bind(scope)
    .bind(limit)
    .fetch_all(db)
    .await?)
}

/// One event by id.
pub async fn get(db: &Db, id: i64) -> Result<Option<Event>, StoreError> {
    Ok(sqlx::query_as("SELECT * FROM events WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await?)
}

/// The newest event's id (0 when there is none): where a stream without a cursor starts.
pub async fn last_id(db: impl super::Conn<'_>) -> Result<i64, StoreError> {
    Ok(
        sqlx::query_scalar("SELECT COALESCE(MAX(id), 0) FROM events")
            .fetch_one(db)
            .await?,
    )
}

/// Forgets events older than `before` (ms); how many.
pub async fn sweep(db: impl super::Conn<'_>, before: i64) -> Result<u64, StoreError> {
    Ok(sqlx::query("DELETE FROM events WHERE created_at < ?")
        .bind(before)
        .execute(db)
        .await?
        .rows_affected())
}

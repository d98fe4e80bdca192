//! Idempotency keys: the first answer to a POST, kept for its `Idempotency-Key` so that a
//! retry gets it again instead of doing the work twice.

use super::{Db, StoreError};

/// What a request with an idempotency key finds.
#[derive(Debug, PartialEq, Eq)]
pub enum Claim {
    /// The key is new (or its last use expired or was abandoned): this request runs.
    New,
    /// A request with this key is still running.
    InFlight,
    /// A request with this key was answered.
    Answered(Answer),
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Answer {
    pub request_hash: String,
    pub status: u16,
    pub content_type: Option<String>,
    pub body: Vec<u8>,
}

/// A kept row: request hash, status (none while running), content type, body.
type Kept = (String, Option<i64>, Option<String>, Option<Vec<u8>>);

/// Claims `key` for a request of `request_hash` by API key `key_id`, at `now` (ms): uses older
/// than `expired_before` are forgotten, and a running one started before `abandoned_before`
/// is taken over.
pub async fn claim(
    db: &Db,
    key_id: i64,
    key: &str,
    request_hash: &str,
    now: i64,
    expired_before: i64,
    abandoned_before: i64,
) -> Result<Claim, StoreError> {
    let mut tx = db.write().await?;
    sqlx::query(
        "DELETE FROM idempotency WHERE key_id = ? AND key = ?
           AND (created_at < ? OR (status IS NULL AND created_at < ?))",
    )
    .bind(key_id)
    .bind(key)
    .bind(expired_before)
    .bind(abandoned_before)
    .execute(&mut tx)
    .await?;
    let row: Option<Kept> = sqlx::query_as(
        "SELECT request_hash, status, content_type, body FROM idempotency WHERE key_id = ? AND key = ?",
    )
    .bind(key_id)
    .bind(key)
    .fetch_optional(&mut tx)
    .await?;
    let claim = match row {
        None => {
            sqlx::query(
                "INSERT INTO idempotency (key_id, key, request_hash, created_at) VALUES (?, ?, ?, ?)",
            )
            .bind(key_id)
            .bind(key)
            .bind(request_hash)
            .bind(now)
            .execute(&mut tx)
            .await?;
            Claim::New
        }
        Some((_, None, _, _)) => Claim::InFlight,
        Some((request_hash, Some(status), content_type, body)) => Claim::Answered(Answer {
            request_hash,
            status: u16::try_from(status).unwrap_or(500),
            content_type,
            body: body.unwrap_or_default(),
        }),
    };
    tx.commit().await?;
    Ok(claim)
}

/// Keeps the answer to the request that claimed `key`.
pub async fn answer(
    db: &Db,
    key_id: i64,
    key: &str,
    status: u16,
    content_type: Option<&str>,
    body: &[u8],
) -> Result<(), StoreError> {
    let mut tx = db.write().await?;
    sqlx::query(
        "UPDATE idempotency SET status = ?, content_type = ?, body = ?
          WHERE key_id = ? AND key = ? AND status IS NULL",
    )
    .bind(i64::from(status))
    .bind(content_type)
    .bind(body)
    .bind(key_id)
    .bind(key)
    .execute(&mut tx)
    .await?;
    tx.commit().await?;
    Ok(())
}

/// Gives `key` back unanswered (the request failed on the server's side, or was cut short):
/// a retry runs again.
pub async fn release(db: &Db, key_id: i64, key: &str) -> Result<(), StoreError> {
    sqlx::query("DELETE FROM idempotency WHERE key_id = ? AND key = ? AND status IS NULL")
        .bind(key_id)
        .bind(key)
        .execute(db)
        .await?;
    Ok(())
}

/// Forgets every use older than `before` (ms); how many.
pub async fn sweep(db: impl super::Conn<'_>, before: i64) -> Result<u64, StoreError> {
    Ok(sqlx::query("DELETE FROM idempotency WHERE created_at < ?")
        .bind(before)
        .execute(db)
        .await?
        .rows_affected())
}

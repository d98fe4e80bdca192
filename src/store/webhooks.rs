//! Webhooks and the log of their deliveries.

use sqlx::FromRow;

use super::{now_ms, Db, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Webhook {
    pub id: i64,
    /// The API key that registered it: its assets bound what the webhook hears.
    pub key_id: i64,
    pub url: String,
    /// The HMAC key its deliveries are signed with.
    pub secret: String,
    /// Only this asset's events; None: every asset its key may see.
    pub asset_id: Option<i64>,
    /// JSON list of the event kinds it takes; None: all.
    pub kinds: Option<String>,
    /// The last event fanned out to it.
    pub cursor: i64,
    pub created_at: i64,
}

impl Webhook {
    pub fn kind_list(&self) -> Option<Vec<String>> {
        self.kinds
            .as_deref()
            .map(|k| serde_json::from_str(k).unwrap_or_default())
    }
}

#[derive(Debug, Clone, FromRow)]
pub struct Delivery {
    pub id: i64,
    pub webhook_id: i64,
    pub event_id: i64,
    pub attempt: i64,
    /// The receiver's HTTP status; None when it could not be reached.
    pub status: Option<i64>,
    pub error: Option<String>,
    pub duration_ms: i64,
    pub created_at: i64,
}

pub struct NewWebhook<'a> {
    pub key_id: i64,
    pub url: &'a str,
    pub secret: &'a str,
    pub asset_id: Option<i64>,
    pub kinds: Option<&'a [String]>,
    /// Events after this one are delivered: the newest when it is registered.
    pub cursor: i64,
}

pub async fn create(db: &Db, new: &NewWebhook<'_>) -> Result<Webhook, StoreError> {
    Ok(sqlx::query_as(
        "INSERT INTO webhooks (key_id, url, secret, asset_id, kinds, cursor, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING *",
    )
    .bind(new.key_id)
    .bind(new.url)
    .bind(new.secret)
    .bind(new.asset_id)
    .bind(
        new.kinds
            .map(|k| serde_json::to_string(k).unwrap_or_else(|_| "[]".into())),
    )
    .bind(new.cursor)
    .bind(now_ms())
    .fetch_one(db)
    .await?)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<Webhook>, StoreError> {
    Ok(sqlx::query_as("SELECT * FROM webhooks WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await?)
}

pub async fn list(db: impl super::Conn<'_>) -> Result<Vec<Webhook>, StoreError> {
    Ok(sqlx::query_as("SELECT * FROM webhooks ORDER BY id")
        .fetch_all(db)
        .await?)
}

pub async fn delete(db: &Db, id: i64) -> Result<bool, StoreError> {
    Ok(sqlx::query("DELETE FROM webhooks WHERE id = ?")
        .bind(id)
        .execute(db)
        .await?
        .rows_affected()
        > 0)
}

/// Moves the webhook's cursor from `from` to `to`, in the unit of work that queued the
/// deliveries in between; false when another process moved it first (it queued them).
pub async fn advance(tx: &mut Tx, id: i64, from: i64, to: i64) -> Result<bool, StoreError> {
    Ok(
        sqlx::query("UPDATE webhooks SET cursor = ? WHERE id = ? AND cursor = ?")
            .bind(to)
            .bind(id)
            .bind(from)
            .execute(&mut *tx)
            .await?
            .rows_affected()
            == 1,
    )
}

pub struct Attempt<'a> {
    pub webhook_id: i64,
    pub event_id: i64,
    pub attempt: i64,
    pub status: Option<u16>,
    pub error: Option<&'a str>,
    pub duration_ms: i64,
}

pub async fn log(db: &Db, a: &Attempt<'_>) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO webhook_deliveries (webhook_id, event_id, attempt, status, error, duration_ms, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(a.webhook_id)
    .bind(a.event_id)
    .bind(a.attempt)
    .bind(a.status.map(i64::from))
    .bind(a.error)
    .bind(a.duration_ms)
    .bind(now_ms())
    .execute(db)
    .await?;
    Ok(())
}

/// The webhook's latest `limit` attempts, newest first.
pub async fn deliveries(db: &Db, webhook_id: i64, limit: i64) -> Result<Vec<Delivery>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT * FROM webhook_deliveries WHERE webhook_id = ? ORDER BY id DESC LIMIT ?",
    )
    .bind(webhook_id)
    .bind(limit)
    .fetch_all(db)
    .await?)
}

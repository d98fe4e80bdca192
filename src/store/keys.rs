//! API keys, stored as SHA-256 hashes.

use sqlx::FromRow;

use super::{now_ms, Db, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct ApiKey {
    pub id: i64,
    pub name: String,
    pub prefix: String,
    pub key_hash: String,
    pub scopes: String,
    pub asset_ids: Option<String>,
    pub created_at: i64,
    pub expires_at: Option<i64>,
    pub revoked_at: Option<i64>,
}

impl ApiKey {
    pub fn scope_list(&self) -> Vec<String> {
        serde_json::from_str(&self.scopes).unwrap_or_default()
    }
    pub fn asset_list(&self) -> Option<Vec<i64>> {
        self.asset_ids
            .as_deref()
            .map(|s| serde_json::from_str(s).unwrap_or_default())
    }
}

pub struct NewKey<'a> {
    pub name: &'a str,
    pub prefix: &'a str,
    pub key_hash: &'a str,
    pub scopes: &'a [String],
    pub asset_ids: Option<&'a [i64]>,
    pub expires_at: Option<i64>,
}

pub async fn create(tx: &mut Tx, new: &NewKey<'_>) -> Result<ApiKey, StoreError> {
    sqlx::query_as(
        "INSERT INTO api_keys (name, prefix, key_hash, scopes, asset_ids, created_at, expires_at)
         VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING *",
    )
    .bind(new.name)
    .bind(new.prefix)
    .bind(new.key_hash)
    .bind(serde_json::to_string(new.scopes).unwrap_or_else(|_| "[]".into()))
    .bind(super::assets::scope_json(new.asset_ids))
    .bind(now_ms())
    .bind(new.expires_at)
    .fetch_one(&mut *tx)
    .await
    .map_err(StoreError::from)
}

pub async fn find_by_hash(pool: &Db, key_hash: &str) -> Result<Option<ApiKey>, StoreError> {
    sqlx::query_as("SELECT * FROM api_keys WHERE key_hash = ?")
        .bind(key_hash)
        .fetch_optional(pool)
        .await
        .map_err(StoreError::from)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<ApiKey>, StoreError> {
    sqlx::query_as("SELECT * FROM api_keys WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

pub async fn list(pool: &Db) -> Result<Vec<ApiKey>, StoreError> {
    sqlx::query_as("SELECT * FROM api_keys ORDER BY id")
        .fetch_all(pool)
        .await
        .map_err(StoreError::from)
}

pub async fn revoke(tx: &mut Tx, id: i64) -> Result<bool, StoreError> {
    let done = sqlx::query("UPDATE api_keys SET revoked_at = COALESCE(revoked_at, ?) WHERE id = ?")
        .bind(now_ms())
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok(done.rows_affected() > 0)
}

pub async fn count(db: impl super::Conn<'_>) -> Result<i64, StoreError> {
    sqlx::query_scalar("SELECT COUNT(*) FROM api_keys")
        .fetch_one(db)
        .await
        .map_err(StoreError::from)
}

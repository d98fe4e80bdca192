//! Resumable (tus) uploads: what is known of each while its bytes arrive, and which photo it
//! became.

use std::collections::HashSet;

use sqlx::FromRow;

use super::{now_ms, Db, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Upload {
    pub id: String,
    pub survey_id: i64,
    /// The API key that created it: only that key continues it.
    pub key_id: i64,
    /// The photo's size in bytes, declared at creation.
    pub length: i64,
    pub file_name: String,
    pub created_at: i64,
    pub expires_at: i64,
    /// The photo it became, once complete and accepted.
    pub image_id: Option<i64>,
    /// `created` or `duplicate` (the same bytes were in the asset already).
    pub outcome: Option<String>,
}

pub struct NewUpload<'a> {
    pub id: &'a str,
    pub survey_id: i64,
    pub key_id: i64,
    pub length: i64,
    pub file_name: &'a str,
    pub expires_at: i64,
}

pub async fn create(db: &Db, new: &NewUpload<'_>) -> Result<Upload, StoreError> {
    Ok(sqlx::query_as(
        "INSERT INTO uploads (id, survey_id, key_id, length, file_name, created_at, expires_at)
         VALUES (?, ?, ?, ?, ?, ?, ?) RETURNING *",
    )
    .bind(new.id)
    .bind(new.survey_id)
    .bind(new.key_id)
    .bind(new.length)
    .bind(new.file_name)
    .bind(now_ms())
    .bind(new.expires_at)
    .fetch_one(db)
    .await?)
}

pub async fn get(db: impl super::Conn<'_>, id: &str) -> Result<Option<Upload>, StoreError> {
    Ok(sqlx::query_as("SELECT * FROM uploads WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await?)
}

/// Records the photo a complete upload became, in the unit of work that stored it.
pub async fn finish(tx: &mut Tx, id: &str, image_id: i64, outcome: &str) -> Result<(), StoreError> {
    sqlx::query("UPDATE uploads SET image_id = ?, outcome = ? WHERE id = ?")
        .bind(image_id)
        .bind(outcome)
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

pub async fn delete(db: &Db, id: &str) -> Result<bool, StoreError> {
    Ok(sqlx::query("DELETE FROM uploads WHERE id = ?")
        .bind(id)
        .execute(db)
        .await?
        .rows_affected()
        > 0)
}

/// Forgets the uploads that expired before `now` (ms); the ids of those still holding bytes
/// (no photo yet), whose bytes the caller removes.
pub async fn expire(db: &Db, now: i64) -> Result<Vec<String>, StoreError> {
    let ids: Vec<(String, Option<i64>)> =
        sqlx::query_as("DELETE FROM uploads WHERE expires_at < ? RETURNING id, image_id")
            .bind(now)
            .fetch_all(db)
            .await?;
    Ok(ids
        .into_iter()
        .filter(|(_, image)| image.is_none())
        .map(|(id, _)| id)
        .collect())
}

/// Every upload still known.
pub async fn all_ids(db: impl super::Conn<'_>) -> Result<HashSet<String>, StoreError> {
    let ids: Vec<String> = sqlx::query_scalar("SELECT id FROM uploads")
        .fetch_all(db)
        .await?;
    Ok(ids.into_iter().collect())
}

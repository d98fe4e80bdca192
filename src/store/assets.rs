//! Assets: the structures under inspection.

use sqlx::FromRow;

use super::{now_ms, Db, Page, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Asset {
    pub id: i64,
    pub name: String,
    pub description: Option<String>,
    pub created_at: i64,
    pub updated_at: i64,
}

/// The assets a key may see: `None` is every asset.
pub fn scope_json(allowed: Option<&[i64]>) -> Option<String> {
    allowed.map(|ids| serde_json::to_string(ids).unwrap_or_else(|_| "[]".into()))
}

pub async fn create(
    tx: &mut Tx,
    name: &str,
    description: Option<&str>,
) -> Result<Asset, StoreError> {
    let now = now_ms();
    sqlx::query_as(
        "INSERT INTO assets (name, description, created_at, updated_at) VALUES (?, ?, ?, ?) RETURNING *",
    )
    .bind(name)
    .bind(description)
    .bind(now)
    .bind(now)
    .fetch_one(&mut *tx)
    .await.map_err(StoreError::from)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<Asset>, StoreError> {
    sqlx::query_as("SELECT * FROM assets WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

pub async fn list(
    pool: &Db,
    allowed: Option<&[i64]>,
    page: Page,
) -> Result<(Vec<Asset>, i64), StoreError> {
    let scope = scope_json(allowed);
    let total: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM assets WHERE (?1 IS NULL OR id IN (SELECT CAST(value AS BIGINT) FROM json_each(?1)))",
    )
    .bind(&scope)
    .fetch_one(pool)
    .await?;
    let rows = sqlx::query_as(
        "SELECT * FROM assets WHERE (?1 IS NULL OR id IN (SELECT CAST(value AS BIGINT) FROM json_each(?1)))
         AND (?4 IS NULL OR id > ?4) ORDER BY id LIMIT ?2 OFFSET ?3",
    )
    .bind(&scope)
    .bind(page.limit)
    .bind(page.offset)
    .bind(page.after)
    .fetch_all(pool)
    .await?;
    Ok((rows, total))
}

/// `description: Some(None)` clears it; `None` leaves it.
pub async fn update(
    tx: &mut Tx,
    id: i64,
    name: Option<&str>,
    description: Option<Option<&str>>,
) -> Result<Option<Asset>, StoreError> {
    sqlx::query_as(
        "UPDATE assets SET name = COALESCE(?2, name),
                description = CASE WHEN ?3 <> 0 THEN ?4 ELSE description END,
                updated_at = ?5
         WHERE id = ?1 RETURNING *",
    )
    .bind(id)
    .bind(name)
    .bind(description.is_some())
    .bind(description.flatten())
    .bind(now_ms())
    .fetch_optional(&mut *tx)
    .await
    .map_err(StoreError::from)
}

/// Deletes the asset with its surveys and images; returns the content hashes it held.
pub async fn delete(tx: &mut Tx, id: i64) -> Result<Option<Vec<String>>, StoreError> {
    let hashes: Vec<String> =
        sqlx::query_scalar("SELECT DISTINCT sha256 FROM images WHERE asset_id = ?")
            .bind(id)
            .fetch_all(&mut *tx)
            .await?;
    let done = sqlx::query("DELETE FROM assets WHERE id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok((done.rows_affected() > 0).then_some(hashes))
}

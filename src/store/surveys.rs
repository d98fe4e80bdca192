//! Surveys: one inspection of an asset, on a date, from a source.

use sqlx::FromRow;

use super::{now_ms, Db, Page, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Survey {
    pub id: i64,
    pub asset_id: i64,
    pub name: String,
    pub captured_on: String,
    pub source: String,
    pub detection: String,
    pub created_at: i64,
    pub image_count: i64,
}

const SELECT: &str = "SELECT s.*, (SELECT COUNT(*) FROM images i WHERE i.survey_id = s.id) AS image_count FROM surveys s";

pub struct NewSurvey<'a> {
    pub asset_id: i64,
    pub name: &'a str,
    pub captured_on: &'a str,
    pub source: &'a str,
    pub detection: &'a str,
}

pub async fn create(tx: &mut Tx, new: &NewSurvey<'_>) -> Result<Survey, StoreError> {
    let id: i64 = sqlx::query_scalar(
        "INSERT INTO surveys (asset_id, name, captured_on, source, detection, created_at)
         VALUES (?, ?, ?, ?, ?, ?) RETURNING id",
    )
    .bind(new.asset_id)
    .bind(new.name)
    .bind(new.captured_on)
    .bind(new.source)
    .bind(new.detection)
    .bind(now_ms())
    .fetch_one(&mut *tx)
    .await?;
    sqlx::query_as(&format!("{SELECT} WHERE s.id = ?"))
        .bind(id)
        .fetch_one(&mut *tx)
        .await
        .map_err(StoreError::from)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<Survey>, StoreError> {
    sqlx::query_as(&format!("{SELECT} WHERE s.id = ?"))
        .bind(id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

pub async fn list(pool: &Db, asset_id: i64, page: Page) -> Result<(Vec<Survey>, i64), StoreError> {
    let total = sqlx::query_scalar("SELECT COUNT(*) FROM surveys WHERE asset_id = ?")
        .bind(asset_id)
        .fetch_one(pool)
        .await?;
    // By cursor: the surveys after survey `after` in (capture date, id) order.
    let rows = sqlx::query_as(&format!(
        "{SELECT} WHERE s.asset_id = ?1 AND (?4 IS NULL OR (s.captured_on, s.id) >
             (SELECT captured_on, id FROM surveys WHERE id = ?4))
         ORDER BY s.captured_on, s.id LIMIT ?2 OFFSET ?3"
    ))
    .bind(asset_id)
    .bind(page.limit)
    .bind(page.offset)
    .bind(page.after)
    .fetch_all(pool)
    .await?;
    Ok((rows, total))
}

/// Each survey of the asset and its source (`uav` or `manual`).
pub async fn sources(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<std::collections::HashMap<i64, String>, StoreError> {
    let rows: Vec<(i64, String)> =
        sqlx::query_as("SELECT id, source FROM surveys WHERE asset_id = ?")
            .bind(asset_id)
            .fetch_all(db)
            .await?;
    Ok(rows.into_iter().collect())
}

/// Deletes the survey and its images; returns the content hashes they held.
pub async fn delete(tx: &mut Tx, id: i64) -> Result<Option<Vec<String>>, StoreError> {
    let hashes: Vec<String> =
        sqlx::query_scalar("SELECT DISTINCT sha256 FROM images WHERE survey_id = ?")
            .bind(id)
            .fetch_all(&mut *tx)
            .await?;
    let done = sqlx::query("DELETE FROM surveys WHERE id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok((done.rows_affected() > 0).then_some(hashes))
}

//! Images: one photo each, its metadata and its pipeline state.

use std::collections::HashSet;

use sqlx::FromRow;

use super::{now_ms, Db, Page, StoreError, Tx};
use trestle_vision::exif::Exif;

#[derive(Debug, Clone, FromRow)]
pub struct Image {
    pub id: i64,
    pub asset_id: i64,
    pub survey_id: i64,
    pub sha256: String,
    pub file_name: String,
    pub content_type: String,
    pub byte_size: i64,
    pub width: i64,
    pub height: i64,
    pub created_at: i64,
    pub captured_at: Option<String>,
    pub gps_lat: Option<f64>,
    pub gps_lon: Option<f64>,
    pub gps_alt: Option<f64>,
    pub camera_make: Option<String>,
    pub camera_model: Option<String>,
    pub orientation: Option<i64>,
    pub gimbal_yaw: Option<f64>,
    pub gimbal_pitch: Option<f64>,
    pub gimbal_roll: Option<f64>,
    pub ingested_at: Option<i64>,
    pub detected_at: Option<i64>,
    pub indexed_at: Option<i64>,
    pub matched_at: Option<i64>,
    pub failed_at: Option<i64>,
    pub last_error: Option<String>,
}

pub struct NewImage<'a> {
    pub asset_id: i64,
    pub survey_id: i64,
    pub sha256: &'a str,
    pub file_name: &'a str,
    pub content_type: &'a str,
    pub byte_size: i64,
    pub width: i64,
    pub height: i64,
}

pub async fn find_by_hash(
    tx: &mut Tx,
    asset_id: i64,
    sha256: &str,
) -> Result<Option<Image>, StoreError> {
    sqlx::query_as("SELECT * FROM images WHERE asset_id = ? AND sha256 = ?")
        .bind(asset_id)
        .bind(sha256)
        .fetch_optional(&mut *tx)
        .await
        .map_err(StoreError::from)
}

pub async fn insert(tx: &mut Tx, new: &NewImage<'_>) -> Result<Image, StoreError> {
    sqlx::query_as(
        "INSERT INTO images (asset_id, survey_id, sha256, file_name, content_type, byte_size, width, height, created_at)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING *",
    )
    .bind(new.asset_id)
    .bind(new.survey_id)
    .bind(new.sha256)
    .bind(new.file_name)
    .bind(new.content_type)
    .bind(new.byte_size)
    .bind(new.width)
    .bind(new.height)
    .bind(now_ms())
    .fetch_one(&mut *tx)
    .await.map_err(StoreError::from)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<Image>, StoreError> {
    sqlx::query_as("SELECT * FROM images WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

pub async fn list_by_survey(
    pool: &Db,
    survey_id: i64,
    page: Page,
) -> Result<(Vec<Image>, i64), StoreError> {
    let total = sqlx::query_scalar("SELECT COUNT(*) FROM images WHERE survey_id = ?")
        .bind(survey_id)
        .fetch_one(pool)
        .await?;
    let rows = sqlx::query_as(
        "SELECT * FROM images WHERE survey_id = ?1 AND (?4 IS NULL OR id > ?4)
         ORDER BY id LIMIT ?2 OFFSET ?3",
    )
    .bind(survey_id)
    .bind(page.limit)
    .bind(page.offset)
    .bind(page.after)
    .fetch_all(pool)
    .await?;
    Ok((rows, total))
}

/// Records what the ingest task read from the file; clears an earlier failure.
pub async fn set_ingested(tx: &mut Tx, id: i64, exif: &Exif) -> Result<bool, StoreError> {
    let done = sqlx::query(
        "UPDATE images SET captured_at = ?, gps_lat = ?, gps_lon = ?, gps_alt = ?, camera_make = ?,
                camera_model = ?, orientation = ?, gimbal_yaw = ?, gimbal_pitch = ?, gimbal_roll = ?,
                ingested_at = ?, failed_at = NULL, last_error = NULL
         WHERE id = ?",
    )
    .bind(&exif.captured_at)
    .bind(exif.gps.map(|g| g.lat))
    .bind(exif.gps.map(|g| g.lon))
    .bind(exif.gps.and_then(|g| g.alt))
    .bind(&exif.camera_make)
    .bind(&exif.camera_model)
    .bind(exif.orientation.map(i64::from))
    .bind(exif.gimbal.map(|g| g.yaw))
    .bind(exif.gimbal.map(|g| g.pitch))
    .bind(exif.gimbal.map(|g| g.roll))
    .bind(now_ms())
    .bind(id)
    .execute(&mut *tx)
    .await?;
    Ok(done.rows_affected() > 0)
}

/// The pipeline steps a photo goes through after ingest.
#[derive(Debug, Clone, Copy)]
pub enum Stage {
    Detected,
    Indexed,
    Matched,
}

pub async fn set_stage(tx: &mut Tx, id: i64, stage: Stage) -> Result<bool, StoreError> {
    let column = match stage {
        Stage::Detected => "detected_at",
        Stage::Indexed => "indexed_at",
        Stage::Matched => "matched_at",
    };
    let done = sqlx::query(&format!("UPDATE images SET {column} = ? WHERE id = ?"))
        .bind(now_ms())
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok(done.rows_affected() > 0)
}

/// When a photo's matching inputs last changed: its features (indexed_at) or its detections (detected_at).
pub fn match_version(image: &Image) -> i64 {
    image
        .indexed_at
        .unwrap_or(0)
        .max(image.detected_at.unwrap_or(0))
}

/// The indexed photos of the asset whose matching inputs changed before this photo's did
/// (ties broken by id). Each pair is matched by whichever of its two photos changed last, so
/// every pair is matched once after each change.
pub async fn changed_before(
    db: impl super::Conn<'_>,
    image: &Image,
) -> Result<Vec<Image>, StoreError> {
    sqlx::query_as(
        "SELECT * FROM images WHERE asset_id = ?1 AND id != ?2 AND indexed_at IS NOT NULL
           AND (CASE WHEN indexed_at > COALESCE(detected_at, 0) THEN indexed_at ELSE COALESCE(detected_at, 0) END < ?3
                OR (CASE WHEN indexed_at > COALESCE(detected_at, 0) THEN indexed_at ELSE COALESCE(detected_at, 0) END = ?3
                    AND id < ?2))
         ORDER BY id",
    )
    .bind(image.asset_id)
    .bind(image.id)
    .bind(match_version(image))
    .fetch_all(db)
    .await
    .map_err(StoreError::from)
}

pub async fn for_survey(
    db: impl super::Conn<'_>,
    survey_id: i64,
) -> Result<Vec<Image>, StoreError> {
    sqlx::query_as("SELECT * FROM images WHERE survey_id = ? ORDER BY id")
        .bind(survey_id)
        .fetch_all(db)
        .await
        .map_err(StoreError::from)
}

pub async fn for_asset(db: impl super::Conn<'_>, asset_id: i64) -> Result<Vec<Image>, StoreError> {
    sqlx::query_as("SELECT * FROM images WHERE asset_id = ? ORDER BY id")
        .bind(asset_id)
        .fetch_all(db)
        .await
        .map_err(StoreError::from)
}

/// Width and height as the photo is displayed (EXIF orientations 5-8 swap them).
pub fn oriented_size(image: &Image) -> (u32, u32) {
    let (w, h) = (image.width as u32, image.height as u32);
    if matches!(image.orientation, Some(5..=8)) {
        (h, w)
    } else {
        (w, h)
    }
}

pub async fn set_failed(tx: &mut Tx, id: i64, error: &str) -> Result<(), StoreError> {
    sqlx::query("UPDATE images SET failed_at = ?, last_error = ? WHERE id = ?")
        .bind(now_ms())
        .bind(error)
        .bind(id)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// Deletes the image row; returns its content hash.
pub async fn delete(tx: &mut Tx, id: i64) -> Result<Option<String>, StoreError> {
    sqlx::query_scalar("DELETE FROM images WHERE id = ? RETURNING sha256")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(StoreError::from)
}

pub async fn hash_is_referenced(
    db: impl super::Conn<'_>,
    sha256: &str,
) -> Result<bool, StoreError> {
    let super::Flag(referenced) =
        sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM images WHERE sha256 = ?)")
            .bind(sha256)
            .fetch_one(db)
            .await?;
    Ok(referenced)
}

pub async fn all_hashes(db: impl super::Conn<'_>) -> Result<HashSet<String>, StoreError> {
    let rows: Vec<String> = sqlx::query_scalar("SELECT DISTINCT sha256 FROM images")
        .fetch_all(db)
        .await?;
    Ok(rows.into_iter().collect())
}

pub async fn all_ids(db: impl super::Conn<'_>) -> Result<HashSet<i64>, StoreError> {
    let rows: Vec<i64> = sqlx::query_scalar("SELECT id FROM images")
        .fetch_all(db)
        .await?;
    Ok(rows.into_iter().collect())
}

#[derive(Debug, Clone, Default, FromRow)]
pub struct Progress {
    pub images_total: i64,
    pub ingested: i64,
    pub detected: i64,
    pub indexed: i64,
    pub matched: i64,
    pub failed: i64,
}

pub async fn progress(pool: &Db, asset_id: i64) -> Result<Progress, StoreError> {
    sqlx::query_as(
        "SELECT COUNT(*) AS images_total,
                COUNT(ingested_at) AS ingested,
                COUNT(detected_at) AS detected,
                COUNT(indexed_at) AS indexed,
                COUNT(matched_at) AS matched,
                COUNT(failed_at) AS failed
         FROM images WHERE asset_id = ?",
    )
    .bind(asset_id)
    .fetch_one(pool)
    .await
    .map_err(StoreError::from)
}

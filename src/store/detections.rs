//! Detections: regions of one photo with a class, a mask (COCO RLE) and measurements.

use sqlx::FromRow;

use super::{now_ms, Flag, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Detection {
    pub id: i64,
    pub image_id: i64,
    pub asset_id: i64,
    pub class: String,
    pub score: Option<f64>,
    pub bbox_x: i64,
    pub bbox_y: i64,
    pub bbox_w: i64,
    pub bbox_h: i64,
    pub area: i64,
    pub rle: String,
    pub mask_width: i64,
    pub mask_height: i64,
    pub source: String,
    pub external_id: Option<i64>,
    pub created_at: i64,
    pub length_px: f64,
    /// The model (name and version) that made it; None for imported detections.
    pub model: Option<String>,
    /// Widest point, pixels (model detections).
    pub width_px: Option<f64>,
    /// Simplified outlines as JSON `[[x0, y0, x1, y1, …], …]` (model detections).
    pub polygons: Option<String>,
    /// The photo's scale where a ruler gave one.
    pub mm_per_px: Option<f64>,
    /// Imported with COCO `iscrowd: 1`; matched like any other, given back by the export.
    #[sqlx(try_from = "Flag")]
    pub crowd: bool,
}

impl Detection {
    /// `length_px` in millimetres, where the photo's scale is known.
    pub fn length_mm(&self) -> Option<f64> {
        self.mm_per_px.map(|s| self.length_px * s)
    }

    /// The widest point in millimetres, where the photo's scale is known.
    pub fn max_width_mm(&self) -> Option<f64> {
        self.mm_per_px.zip(self.width_px).map(|(s, w)| w * s)
    }
}

pub struct NewDetection {
    pub class: String,
    pub score: Option<f64>,
    pub bbox: [u32; 4],
    pub area: u64,
    /// Estimated length of a thin region, pixels.
    pub length_px: f64,
    pub rle: String,
    pub mask_width: u32,
    pub mask_height: u32,
    pub external_id: Option<i64>,
    pub model: Option<String>,
    pub width_px: Option<f64>,
    pub polygons: Option<String>,
    pub mm_per_px: Option<f64>,
    pub crowd: bool,
}

/// Replaces the photo's detections from `source`; matches and chain memberships of the old
/// ones go with them (foreign keys).
pub async fn replace(
    tx: &mut Tx,
    image_id: i64,
    asset_id: i64,
    source: &str,
    new: &[NewDetection],
) -> Result<Vec<i64>, StoreError> {
    sqlx::query("DELETE FROM detections WHERE image_id = ? AND source = ?")
        .bind(image_id)
        .bind(source)
        .execute(&mut *tx)
        .await?;
    let now = now_ms();
    let mut ids = Vec::with_capacity(new.len());
    for d in new {
        let id: i64 = sqlx::query_scalar(
            "INSERT INTO detections (image_id, asset_id, class, score, bbox_x, bbox_y, bbox_w, bbox_h, area, rle,
                                     mask_width, mask_height, source, external_id, created_at, length_px,
                                     model, width_px, polygons, mm_per_px, crowd)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
        )
        .bind(image_id)
        .bind(asset_id)
        .bind(&d.class)
        .bind(d.score)
        .bind(i64::from(d.bbox[0]))
        .bind(i64::from(d.bbox[1]))
        .bind(i64::from(d.bbox[2]))
        .bind(i64::from(d.bbox[3]))
        .bind(d.area as i64)
        .bind(&d.rle)
        .bind(i64::from(d.mask_width))
        .bind(i64::from(d.mask_height))
        .bind(source)
        .bind(d.external_id)
        .bind(now)
        .bind(d.length_px)
        .bind(&d.model)
        .bind(d.width_px)
        .bind(&d.polygons)
        .bind(d.mm_per_px)
        .bind(d.crowd)
        .fetch_one(&mut *tx)
        .await?;
        ids.push(id);
    }
    Ok(ids)
}

pub async fn for_image(
    db: impl super::Conn<'_>,
    image_id: i64,
) -> Result<Vec<Detection>, StoreError> {
    sqlx::query_as("SELECT * FROM detections WHERE image_id = ? ORDER BY id")
        .bind(image_id)
        .fetch_all(db)
        .await
        .map_err(StoreError::from)
}

/// Each detection's photo, class and bounding box `[x, y, w, h]`, without its mask.
pub async fn boxes_for_asset(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<(i64, String, [i64; 4])>, StoreError> {
    let rows: Vec<(i64, String, i64, i64, i64, i64)> = sqlx::query_as(
        "SELECT image_id, class, bbox_x, bbox_y, bbox_w, bbox_h FROM detections WHERE asset_id = ? ORDER BY id",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await?;
    Ok(rows
        .into_iter()
        .map(|(image, class, x, y, w, h)| (image, class, [x, y, w, h]))
        .collect())
}

/// Detections of defect classes (not rulers, gauges or columns) per photo of a survey, for
/// the photos that have any.
pub async fn defects_per_image(
    db: impl super::Conn<'_>,
    survey_id: i64,
) -> Result<std::collections::HashMap<i64, i64>, StoreError> {
    let not_defects = serde_json::to_string(trestle_core::NOT_DEFECTS).unwrap_or_default();
    let rows: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT d.image_id, COUNT(*) FROM detections d JOIN images i ON i.id = d.image_id
          WHERE i.survey_id = ? AND d.class NOT IN (SELECT value FROM json_each(?))
          GROUP BY d.image_id",
    )
    .bind(survey_id)
    .bind(not_defects)
    .fetch_all(db)
    .await?;
    Ok(rows.into_iter().collect())
}

pub async fn for_asset(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<Detection>, StoreError> {
    sqlx::query_as("SELECT * FROM detections WHERE asset_id = ? ORDER BY id")
        .bind(asset_id)
        .fetch_all(db)
        .await
        .map_err(StoreError::from)
}

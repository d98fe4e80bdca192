//! Matched photo pairs (overlaps) and the defect matches found in them.

use sqlx::FromRow;

use super::{now_ms, Flag, Page, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Overlap {
    pub image_a: i64,
    pub image_b: i64,
    pub asset_id: i64,
    pub s_sift: Option<f64>,
    pub s_cnn: Option<f64>,
    pub s: Option<f64>,
    pub tentative: i64,
    pub inliers: i64,
    pub model: Option<String>,
    #[sqlx(try_from = "Flag")]
    pub verified: bool,
    pub homography: Option<String>,
    pub created_at: i64,
    /// Inlier keypoints, see [`encode_points`].
    pub points: Option<Vec<u8>>,
}

#[derive(Debug, Clone, FromRow)]
pub struct DefectMatch {
    pub detection_a: i64,
    pub detection_b: i64,
    pub image_a: i64,
    pub image_b: i64,
    pub asset_id: i64,
    pub votes: i64,
    pub agreement: Option<f64>,
    pub created_at: i64,
    /// The keypoint matches that voted, see [`encode_points`].
    pub points: Option<Vec<u8>>,
}

/// A keypoint match between two photos: `[xa, ya, xb, yb]`, pixels of the oriented photos.
pub type PointPair = [f32; 4];

/// Packs point pairs as little-endian f32 quadruples.
pub fn encode_points(points: &[PointPair]) -> Vec<u8> {
    points
        .iter()
        .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
        .collect()
}

/// The inverse of [`encode_points`]; a trailing partial quadruple is ignored.
pub fn decode_points(bytes: &[u8]) -> Vec<PointPair> {
    bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8), f(12)]
        })
        .collect()
}

/// The same matches seen from the other photo.
pub fn swap_points(points: &[PointPair]) -> Vec<PointPair> {
    points.iter().map(|p| [p[2], p[3], p[0], p[1]]).collect()
}

pub async fn set_index(
    tx: &mut Tx,
    image_id: i64,
    asset_id: i64,
    words: Option<&[u8]>,
    cnn: Option<(&[u8], Option<&[u8]>)>,
    utility_key: &str,
) -> Result<(), StoreError> {
    sqlx::query("INSERT INTO image_index (image_id, asset_id, words, cnn, cnn_regions, utility_key) VALUES (?, ?, ?, ?, ?, ?)
         ON CONFLICT (image_id) DO UPDATE SET asset_id = excluded.asset_id, words = excluded.words, cnn = excluded.cnn,
             cnn_regions = excluded.cnn_regions, utility_key = excluded.utility_key")
        .bind(image_id)
        .bind(asset_id)
        .bind(words)
        .bind(cnn.map(|c| c.0))
        .bind(cnn.and_then(|c| c.1))
        .bind(utility_key)
        .execute(&mut *tx)
        .await?;
    Ok(())
}

/// The ruler-mask key the photo's features were computed with, if it is indexed.
pub async fn utility_key(
    db: impl super::Conn<'_>,
    image_id: i64,
) -> Result<Option<String>, StoreError> {
    sqlx::query_scalar("SELECT utility_key FROM image_index WHERE image_id = ?")
        .bind(image_id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

/// image id -> encoded bag of words, for the asset.
pub async fn words(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<(i64, Vec<u8>)>, StoreError> {
    sqlx::query_as(
        "SELECT image_id, words FROM image_index WHERE asset_id = ? AND words IS NOT NULL",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await
    .map_err(StoreError::from)
}

/// Whether the photo's CNN descriptor is in the index, with its windows' where `regions`.
pub async fn has_descriptor(
    db: impl super::Conn<'_>,
    image_id: i64,
    regions: bool,
) -> Result<bool, StoreError> {
    sqlx::query_scalar(
        "SELECT cnn IS NOT NULL AND (cnn_regions IS NOT NULL OR ? = 0) FROM image_index WHERE image_id = ?",
    )
        .bind(regions)
        .bind(image_id)
        .fetch_optional(db)
        .await
        .map(|v: Option<Flag>| v.is_some_and(bool::from))
        .map_err(StoreError::from)
}

/// image id -> encoded CNN descriptor and its windows' (where computed), for the asset.
pub async fn descriptors(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<(i64, Vec<u8>, Option<Vec<u8>>)>, StoreError> {
    sqlx::query_as(
        "SELECT image_id, cnn, cnn_regions FROM image_index WHERE asset_id = ? AND cnn IS NOT NULL",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await
    .map_err(StoreError::from)
}

/// The asset's verified pairs, with the homography (image_a -> image_b) where one was kept.
pub async fn verified_pairs(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<(i64, i64, Option<String>, i64)>, StoreError> {
    sqlx::query_as(
        "SELECT image_a, image_b, homography, inliers FROM overlaps WHERE asset_id = ? AND verified = 1 ORDER BY image_a, image_b",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await.map_err(StoreError::from)
}

/// The verified pairs between the given photos, with their homographies (image_a < image_b).
pub async fn verified_among(
    db: impl super::Conn<'_>,
    images: &[i64],
) -> Result<Vec<(i64, i64, Option<String>)>, StoreError> {
    let ids = serde_json::to_string(images).unwrap_or_else(|_| "[]".into());
    sqlx::query_as(
        "SELECT image_a, image_b, homography FROM overlaps WHERE verified = 1
            AND image_a IN (SELECT CAST(value AS BIGINT) FROM json_each(?1))
            AND image_b IN (SELECT CAST(value AS BIGINT) FROM json_each(?1))
          ORDER BY image_a, image_b",
    )
    .bind(ids)
    .fetch_all(db)
    .await
    .map_err(StoreError::from)
}

/// Every pair of the asset that was matched, verified or not (image_a < image_b).
pub async fn matched_pairs(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<(i64, i64)>, StoreError> {
    sqlx::query_as("SELECT image_a, image_b FROM overlaps WHERE asset_id = ?")
        .bind(asset_id)
        .fetch_all(db)
        .await
        .map_err(StoreError::from)
}

/// The asset's pairs that failed to verify when `predicted` was what was known of where they
/// lie (see `NewOverlap::predicted`), as (image_a, image_b).
pub async fn failures(
    db: impl super::Conn<'_>,
    asset_id: i64,
    predicted: i64,
) -> Result<Vec<(i64, i64)>, StoreError> {
    sqlx::query_as(
        "SELECT image_a, image_b FROM overlaps WHERE asset_id = ? AND verified = 0 AND predicted = ?",
    )
    .bind(asset_id)
    .bind(predicted)
    .fetch_all(db)
    .await.map_err(StoreError::from)
}

/// The photos `image` was matched with before.
pub async fn paired_with(db: impl super::Conn<'_>, image: i64) -> Result<Vec<i64>, StoreError> {
    sqlx::query_scalar("SELECT CASE WHEN image_a = ?1 THEN image_b ELSE image_a END FROM overlaps WHERE image_a = ?1 OR image_b = ?1")
        .bind(image)
        .fetch_all(db)
        .await.map_err(StoreError::from)
}

/// Forgets everything matched between `image` and `others` (before matching them again).
pub async fn clear_pairs(tx: &mut Tx, image: i64, others: &[i64]) -> Result<(), StoreError> {
    let others = serde_json::to_string(others).unwrap_or_else(|_| "[]".into());
    sqlx::query(
        "DELETE FROM overlaps WHERE (image_a = ?1 AND image_b IN (SELECT CAST(value AS BIGINT) FROM json_each(?2)))
                                 OR (image_b = ?1 AND image_a IN (SELECT CAST(value AS BIGINT) FROM json_each(?2)))",
    )
    .bind(image)
    .bind(&others)
    .execute(&mut *tx)
    .await?;
    sqlx::query(
        "DELETE FROM defect_matches WHERE (image_a = ?1 AND image_b IN (SELECT CAST(value AS BIGINT) FROM json_each(?2)))
                                       OR (image_b = ?1 AND image_a IN (SELECT CAST(value AS BIGINT) FROM json_each(?2)))",
    )
    .bind(image)
    .bind(&others)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

pub struct NewOverlap {
    pub image_a: i64,
    pub image_b: i64,
    pub s_sift: Option<f64>,
    pub s_cnn: Option<f64>,
    pub s: Option<f64>,
    pub tentative: i64,
    pub inliers: i64,
    pub model: Option<&'static str>,
    pub verified: bool,
    pub homography: Option<String>,
    /// Inlier keypoints, image_a -> image_b as given here (at most a few hundred).
    pub points: Vec<PointPair>,
    /// What was known of where the pair lies when it was matched: 0 nothing, 1 a prediction
    /// (the placement's, or the closure's), 2 the quiet asset's placement, a last try.
    pub predicted: i64,
}

pub async fn insert_overlap(tx: &mut Tx, asset_id: i64, o: &NewOverlap) -> Result<(), StoreError> {
    sqlx::query(
        "INSERT INTO overlaps (image_a, image_b, asset_id, s_sift, s_cnn, s, tentative, inliers, model, verified, homography, created_at, points, predicted)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
         ON CONFLICT (image_a, image_b) DO UPDATE SET asset_id = excluded.asset_id, s_sift = excluded.s_sift,
             s_cnn = excluded.s_cnn, s = excluded.s, tentative = excluded.tentative, inliers = excluded.inliers,
             model = excluded.model, verified = excluded.verified, homography = excluded.homography,
             created_at = excluded.created_at, points = excluded.points, predicted = excluded.predicted",
    )
    .bind(o.image_a.min(o.image_b))
    .bind(o.image_a.max(o.image_b))
    .bind(asset_id)
    .bind(o.s_sift)
    .bind(o.s_cnn)
    .bind(o.s)
    .bind(o.tentative)
    .bind(o.inliers)
    .bind(o.model)
    .bind(o.verified)
    .bind(&o.homography)
    .bind(now_ms())
    .bind(encode_points(&if o.image_a < o.image_b {
        o.points.clone()
    } else {
        swap_points(&o.points)
    }))
    .bind(o.predicted)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

pub async fn insert_defect_match(
    tx: &mut Tx,
    asset_id: i64,
    (detection_a, image_a): (i64, i64),
    (detection_b, image_b): (i64, i64),
    votes: i64,
    agreement: Option<f64>,
    points: &[PointPair],
) -> Result<(), StoreError> {
    let ((da, ia), (db, ib), points) = if detection_a < detection_b {
        (
            (detection_a, image_a),
            (detection_b, image_b),
            points.to_vec(),
        )
    } else {
        (
            (detection_b, image_b),
            (detection_a, image_a),
            swap_points(points),
        )
    };
    sqlx::query(
        "INSERT INTO defect_matches (detection_a, detection_b, image_a, image_b, asset_id, votes, agreement, created_at, points)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)
         ON CONFLICT (detection_a, detection_b) DO UPDATE SET image_a = excluded.image_a, image_b = excluded.image_b,
             asset_id = excluded.asset_id, votes = excluded.votes, agreement = excluded.agreement,
             created_at = excluded.created_at, points = excluded.points",
    )
    .bind(da)
    .bind(db)
    .bind(ia)
    .bind(ib)
    .bind(asset_id)
    .bind(votes)
    .bind(agreement)
    .bind(now_ms())
    .bind(encode_points(&points))
    .execute(&mut *tx)
    .await?;
    Ok(())
}

pub async fn overlaps(
    db: impl super::Conn<'_>,
    asset_id: i64,
    verified_only: bool,
    page: Page,
) -> Result<Vec<Overlap>, StoreError> {
    sqlx::query_as("SELECT * FROM overlaps WHERE asset_id = ? AND (? = 0 OR verified = 1) ORDER BY image_a, image_b LIMIT ? OFFSET ?")
        .bind(asset_id)
        .bind(verified_only)
        .bind(page.limit)
        .bind(page.offset)
        .fetch_all(db)
        .await.map_err(StoreError::from)
}

pub async fn count_overlaps(
    db: impl super::Conn<'_>,
    asset_id: i64,
    verified_only: bool,
) -> Result<i64, StoreError> {
    sqlx::query_scalar(
        "SELECT COUNT(*) FROM overlaps WHERE asset_id = ? AND (? = 0 OR verified = 1)",
    )
    .bind(asset_id)
    .bind(verified_only)
    .fetch_one(db)
    .await
    .map_err(StoreError::from)
}

pub async fn defect_matches(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<Vec<DefectMatch>, StoreError> {
    sqlx::query_as(
        "SELECT * FROM defect_matches WHERE asset_id = ? ORDER BY detection_a, detection_b",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await
    .map_err(StoreError::from)
}

/// One matched pair, as stored (image_a < image_b).
pub async fn overlap(
    db: impl super::Conn<'_>,
    image_a: i64,
    image_b: i64,
) -> Result<Option<Overlap>, StoreError> {
    sqlx::query_as("SELECT * FROM overlaps WHERE image_a = ? AND image_b = ?")
        .bind(image_a.min(image_b))
        .bind(image_a.max(image_b))
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

/// The defect matches between members of one chain.
pub async fn within_chain(
    db: impl super::Conn<'_>,
    chain_id: i64,
) -> Result<Vec<DefectMatch>, StoreError> {
    sqlx::query_as(
        "SELECT m.* FROM defect_matches m
           JOIN chain_members a ON a.detection_id = m.detection_a AND a.chain_id = ?1
           JOIN chain_members b ON b.detection_id = m.detection_b AND b.chain_id = ?1
          ORDER BY m.detection_a, m.detection_b",
    )
    .bind(chain_id)
    .fetch_all(db)
    .await
    .map_err(StoreError::from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_round_trip_and_swap() {
        let p = vec![[1.5, 2.0, 300.25, -4.0], [0.0, 0.0, 1.0, 1.0]];
        assert_eq!(decode_points(&encode_points(&p)), p);
        assert_eq!(swap_points(&p)[0], [300.25, -4.0, 1.5, 2.0]);
        assert!(decode_points(&[1, 2, 3]).is_empty());
    }
}

/// What was known of where a pair lies when it was matched (`overlaps.predicted`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Known {
    /// Nothing placed its photos: plain matching only.
    Nothing = 0,
    /// The placement (or the closure, which asked for it) predicted it: a failed plain match
    /// was tried again guided and described from the other's view.
    Predicted = 1,
    /// Matched a last time under the placement of the quiet asset.
    Last = 2,
}

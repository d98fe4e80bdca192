//! Chains: one physical defect each, as the set of detections that show it.

use std::collections::HashMap;

use sqlx::FromRow;

use super::{now_ms, StoreError, Tx};

#[derive(Debug, Clone, FromRow)]
pub struct Chain {
    pub id: i64,
    pub asset_id: i64,
    pub class: String,
    pub created_at: i64,
    pub updated_at: i64,
}

/// detection id -> chain id, for the asset.
pub async fn memberships(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<HashMap<i64, i64>, StoreError> {
    let rows: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT m.detection_id, m.chain_id FROM chain_members m JOIN chains c ON c.id = m.chain_id WHERE c.asset_id = ?",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await?;
    Ok(rows.into_iter().collect())
}

/// Writes the asset's chains: `chains` pairs an id to keep (or None for a new chain) with its
/// class and members; every other chain of the asset is removed.
pub async fn replace_all(
    tx: &mut Tx,
    asset_id: i64,
    chains: &[(Option<i64>, String, Vec<i64>)],
) -> Result<Vec<i64>, StoreError> {
    let now = now_ms();
    let kept: Vec<i64> = chains.iter().filter_map(|c| c.0).collect();
    sqlx::query(
        "DELETE FROM chains WHERE asset_id = ? AND id NOT IN (SELECT CAST(value AS BIGINT) FROM json_each(?))",
    )
    .bind(asset_id)
    .bind(serde_json::to_string(&kept).unwrap_or_else(|_| "[]".into()))
    .execute(&mut *tx)
    .await?;
    sqlx::query(
        "DELETE FROM chain_members WHERE chain_id IN (SELECT id FROM chains WHERE asset_id = ?)",
    )
    .bind(asset_id)
    .execute(&mut *tx)
    .await?;
    let mut ids = Vec::with_capacity(chains.len());
    for (keep, class, members) in chains {
        let id = match keep {
            Some(id) => {
                sqlx::query("UPDATE chains SET class = ?, updated_at = ? WHERE id = ?")
                    .bind(class)
                    .bind(now)
                    .bind(id)
                    .execute(&mut *tx)
                    .await?;
                *id
            }
            None => {
                sqlx::query_scalar("INSERT INTO chains (asset_id, class, created_at, updated_at) VALUES (?, ?, ?, ?) RETURNING id")
                    .bind(asset_id)
                    .bind(class)
                    .bind(now)
                    .bind(now)
                    .fetch_one(&mut *tx)
                    .await?
            }
        };
        for d in members {
            sqlx::query("INSERT INTO chain_members (detection_id, chain_id) VALUES (?, ?)")
                .bind(d)
                .bind(id)
                .execute(&mut *tx)
                .await?;
        }
        ids.push(id);
    }
    Ok(ids)
}

pub async fn list(db: impl super::Conn<'_>, asset_id: i64) -> Result<Vec<Chain>, StoreError> {
    sqlx::query_as("SELECT * FROM chains WHERE asset_id = ? ORDER BY id")
        .bind(asset_id)
        .fetch_all(db)
        .await
        .map_err(StoreError::from)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<Chain>, StoreError> {
    sqlx::query_as("SELECT * FROM chains WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

/// The chain's largest member detection (by area; the lowest id among equals).
pub async fn largest_member(
    db: impl super::Conn<'_>,
    chain_id: i64,
) -> Result<Option<crate::store::detections::Detection>, StoreError> {
    sqlx::query_as(
        "SELECT d.* FROM detections d JOIN chain_members m ON m.detection_id = d.id
          WHERE m.chain_id = ? ORDER BY d.area DESC, d.id ASC LIMIT 1",
    )
    .bind(chain_id)
    .fetch_optional(db)
    .await
    .map_err(StoreError::from)
}

/// Member detection ids per chain of the asset.
pub async fn members(
    db: impl super::Conn<'_>,
    asset_id: i64,
) -> Result<HashMap<i64, Vec<i64>>, StoreError> {
    let rows: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT m.chain_id, m.detection_id FROM chain_members m JOIN chains c ON c.id = m.chain_id WHERE c.asset_id = ? ORDER BY m.detection_id",
    )
    .bind(asset_id)
    .fetch_all(db)
    .await?;
    let mut out: HashMap<i64, Vec<i64>> = HashMap::new();
    for (c, d) in rows {
        out.entry(c).or_default().push(d);
    }
    Ok(out)
}

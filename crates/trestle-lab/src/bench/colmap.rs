//! The 3D-reconstruction-style peer the paper argues against: COLMAP (Debian's 3.8, CPU SIFT)
//! extracting features from the same photos and matching every pair exhaustively (no
//! vocabulary), with its own geometric verification. We time both steps and count the pairs it
//! verifies, scored against the same overlap truth as our retrieval.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use serde::Serialize;
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::ConnectOptions;

use crate::eval::{overlap_score, OverlapTruth, Score};

#[derive(Debug, Serialize)]
pub struct ColmapResult {
    pub version: String,
    pub photos: usize,
    pub extract: Timing,
    pub matching: Timing,
    pub pairs_matched: usize,
    /// Pairs with at least `min_inliers` geometrically verified matches.
    pub pairs_verified: usize,
    pub min_inliers: i64,
    pub max_features: i32,
    pub max_image_size: u32,
    /// What COLMAP kept per photo (its CPU SIFT gives a keypoint one row per orientation).
    pub mean_keypoints: f64,
    pub retrieval: Option<Score>,
}

/// COLMAP's pair id: `image_id1 * 2147483647 + image_id2`, image_id1 < image_id2.
fn pair_ids(pair_id: i64) -> (i64, i64) {
    let b = pair_id % 2_147_483_647;
    ((pair_id - b) / 2_147_483_647, b)
}

/// CPU seconds (user + system) of this process's waited-for children so far.
fn children_cpu_s() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut u) } != 0 {
        return 0.0;
    }
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    secs(u.ru_utime) + secs(u.ru_stime)
}

/// Wall and CPU seconds of one step.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Timing {
    pub wall_s: f64,
    /// user + system over all its threads: what the step costs whatever else runs meanwhile.
    pub cpu_s: f64,
}

fn colmap(args: &[&str], log: &Path) -> anyhow::Result<Timing> {
    let started = Instant::now();
    let cpu = children_cpu_s();
    let out = Command::new("colmap").args(args).output().map_err(|e| {
        anyhow::anyhow!("colmap: {e} (install it with `apt-get install -y colmap`)")
    })?;
    std::fs::write(log, [&out.stdout[..], &out.stderr[..]].concat())?;
    anyhow::ensure!(
        out.status.success(),
        "colmap {}: {} (log in {})",
        args.first().copied().unwrap_or(""),
        out.status,
        log.display()
    );
    Ok(Timing {
        wall_s: started.elapsed().as_secs_f64(),
        cpu_s: children_cpu_s() - cpu,
    })
}

/// Runs COLMAP on `input/photos` in `work/colmap` (wiped first) with the feature budget our
/// index uses (`max_features` at `max_image_size` long side) and CPU threads = cores.
pub async fn run(
    input: &Path,
    work: &Path,
    max_features: i32,
    max_image_size: u32,
    min_inliers: i64,
) -> anyhow::Result<ColmapResult> {
    let dir = work.join("colmap");
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::create_dir_all(&dir)?;
    let db = dir.join("database.db");
    let db_s = db.display().to_string();
    let photos = input.join("photos").display().to_string();
    let threads = trestle_core::machine::cores().to_string();
    let version = Command::new("colmap")
        .arg("-h")
        .output()
        .ok()
        .and_then(|o| {
            String::from_utf8_lossy(&o.stdout)
                .lines()
                .next()
                .map(|l| l.split(" -- ").next().unwrap_or(l).trim().to_string())
        })
        .unwrap_or_else(|| "COLMAP".into());
    let (features, size, inliers) = (
        max_features.to_string(),
        max_image_size.to_string(),
        min_inliers.to_string(),
    );
    let extract = colmap(
        &[
            "feature_extractor",
            "--database_path",
            &db_s,
            "--image_path",
            &photos,
            "--SiftExtraction.use_gpu",
            "0",
            "--SiftExtraction.num_threads",
            &threads,
            "--SiftExtraction.max_num_features",
            &features,
            "--SiftExtraction.max_image_size",
            &size,
        ],
        &dir.join("feature_extractor.log"),
    )?;
    let matching = colmap(
        &[
            "exhaustive_matcher",
            "--database_path",
            &db_s,
            "--SiftMatching.use_gpu",
            "0",
            "--SiftMatching.num_threads",
            &threads,
            "--SiftMatching.min_num_inliers",
            &inliers,
        ],
        &dir.join("exhaustive_matcher.log"),
    )?;
    let mut conn = SqliteConnectOptions::new()
        .filename(&db)
        .read_only(true)
        .connect()
        .await?;
    let images: std::collections::HashMap<i64, String> =
        sqlx::query_as::<_, (i64, String)>("SELECT image_id, name FROM images")
            .fetch_all(&mut conn)
            .await?
            .into_iter()
            .collect();
    let mean_keypoints: f64 = sqlx::query_scalar("SELECT COALESCE(AVG(rows), 0.0) FROM keypoints")
        .fetch_one(&mut conn)
        .await?;
    let pairs_matched: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM matches")
        .fetch_one(&mut conn)
        .await?;
    let verified: Vec<i64> =
        sqlx::query_scalar("SELECT pair_id FROM two_view_geometries WHERE rows >= ?")
            .bind(min_inliers)
            .fetch_all(&mut conn)
            .await?;
    let names: Vec<(&str, &str)> = verified
        .iter()
        .filter_map(|&p| {
            let (a, b) = pair_ids(p);
            Some((images.get(&a)?.as_str(), images.get(&b)?.as_str()))
        })
        .collect();
    let retrieval = std::fs::read(input.join("overlaps.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<OverlapTruth>(&b).ok())
        .map(|t| overlap_score(&t, names.iter().copied()));
    Ok(ColmapResult {
        version,
        photos: images.len(),
        extract,
        matching,
        pairs_matched: pairs_matched as usize,
        pairs_verified: names.len(),
        min_inliers,
        max_features,
        max_image_size,
        mean_keypoints,
        retrieval,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_ids_decode_colmaps_encoding() {
        assert_eq!(pair_ids(2_147_483_647 + 2), (1, 2));
        assert_eq!(pair_ids(17 * 2_147_483_647 + 150), (17, 150));
    }
}

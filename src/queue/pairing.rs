//! `match`: pairs a photo with the asset's other photos, verifies each pair geometrically and
//! turns verified keypoint matches inside same-class detections into defect matches.

use std::collections::HashMap;

use async_trait::async_trait;

use super::{regions, TaskContext, TaskError, TaskHandler, CHAINS, MATCH, NOT_DEFECTS};
use crate::config::MatchingConfig;
use crate::index::bow::{cosine, Bag, Weights};
use crate::index::{candidates, fused, Photo, Ranking};
use crate::store::detections::{self, Detection};
use crate::store::images::{self, Stage};
use crate::store::matches::{self, NewOverlap};
use crate::store::tasks::{self, Task};
use crate::vision::features::Features;
use crate::vision::geometry::inverse;
use crate::vision::matching::{mutual_matches, verify, Index, MatchSettings, Model};
use crate::vision::votes::{agreement, votes};

pub struct Match;

struct Candidate {
    image_id: i64,
    features: Vec<u8>,
    defects: Vec<Detection>,
    s_sift: Option<f64>,
    s: Option<f64>,
}

/// Retrieval: the earlier-indexed photos worth matching with `image`, with their scores.
async fn choose(
    queue: &crate::queue::Queue,
    image: &images::Image,
    earlier: &[images::Image],
) -> Result<Vec<(i64, Option<f64>, Option<f64>)>, TaskError> {
    let cfg = &queue.config.matching;
    let bags: HashMap<i64, Bag> = matches::words(&queue.pool, image.asset_id)
        .await?
        .into_iter()
        .filter_map(|(id, bytes)| Bag::decode(&bytes).map(|b| (id, b)))
        .collect();
    let weights = Weights::new(bags.values());
    let mine = bags.get(&image.id).map(|b| weights.vector(b));
    let place = |i: &images::Image| Photo {
        id: i.id,
        survey_id: i.survey_id,
        order: (i.captured_at.clone(), i.id),
        gps: i.gps_lat.zip(i.gps_lon),
        s_sift: None,
        s_cnn: None,
    };
    // Scores only for the photos that can be chosen; the survey gives the capture sequence.
    let others: Vec<Photo> = earlier
        .iter()
        .map(|i| Photo {
            s_sift: mine
                .as_ref()
                .zip(bags.get(&i.id))
                .map(|(m, b)| cosine(m, &weights.vector(b))),
            ..place(i)
        })
        .collect();
    let survey: Vec<Photo> = images::for_survey(&queue.pool, image.survey_id)
        .await?
        .iter()
        .map(place)
        .collect();
    let ranking = Ranking {
        top_k: cfg.top_k,
        alpha: cfg.alpha,
        min_score: cfg.min_score,
        sequence_neighbours: cfg.sequence_neighbours,
        gps_radius_m: cfg.gps_radius_m,
        gps_nearest: cfg.gps_nearest,
    };
    let keep = candidates(&place(image), &others, &survey, &ranking);
    Ok(others
        .into_iter()
        .filter(|o| keep.contains(&o.id))
        .map(|o| (o.id, o.s_sift, fused(o.s_sift, o.s_cnn, cfg.alpha)))
        .collect())
}

/// A defect match found in a pair: (detection, image) at each end, votes, mask agreement.
type Found = ((i64, i64), (i64, i64), i64, Option<f64>);

struct PairResult {
    overlap: NewOverlap,
    defects: Vec<Found>,
}

fn defects_of(dets: Vec<Detection>) -> Vec<Detection> {
    dets.into_iter()
        .filter(|d| !NOT_DEFECTS.contains(&d.class.as_str()))
        .collect()
}

/// The whole pairing of one photo, on the CPU pool.
fn pair_all(
    image_id: i64,
    own: &[u8],
    own_defects: &[Detection],
    candidates: &[Candidate],
    cfg: &MatchingConfig,
) -> Result<Vec<PairResult>, String> {
    let fa = Features::decode(own).map_err(|e| e.to_string())?;
    let mut ia = Index::new(&fa).map_err(|e| e.to_string())?;
    let ra = regions(own_defects, cfg.vote_dilate_px);
    let settings = MatchSettings {
        ratio: cfg.ratio,
        min_inliers: cfg.min_inliers,
        ..MatchSettings::default()
    };
    let mut out = Vec::with_capacity(candidates.len());
    for c in candidates {
        let fb = Features::decode(&c.features).map_err(|e| e.to_string())?;
        let mut ib = Index::new(&fb).map_err(|e| e.to_string())?;
        let tentative = mutual_matches(&fa, &mut ia, &fb, &mut ib, settings.ratio)
            .map_err(|e| e.to_string())?;
        let verified = verify(&fa, &fb, &tentative, &settings).map_err(|e| e.to_string())?;
        let mut result = PairResult {
            overlap: NewOverlap {
                image_a: image_id,
                image_b: c.image_id,
                s_sift: c.s_sift,
                s_cnn: None,
                s: c.s,
                tentative: tentative.len() as i64,
                inliers: verified.as_ref().map_or(0, |v| v.inliers.len() as i64),
                model: verified.as_ref().map(|v| match v.model {
                    Model::Homography => "homography",
                    Model::Fundamental => "fundamental",
                }),
                verified: verified.is_some(),
                homography: None,
            },
            defects: vec![],
        };
        if let Some(v) = verified {
            // Stored with the pair oriented image_a < image_b.
            let h_ab = v.homography;
            let stored = if image_id < c.image_id {
                h_ab
            } else {
                h_ab.as_ref().and_then(inverse)
            };
            result.overlap.homography =
                stored.map(|h| serde_json::to_string(&h).unwrap_or_default());
            let rb = regions(&c.defects, cfg.vote_dilate_px);
            for ((da, db), n) in votes(&fa, &fb, &v.inliers, &ra, &rb) {
                if n < cfg.min_votes {
                    continue;
                }
                let (a, b) = (
                    ra.iter().find(|r| r.id == da),
                    rb.iter().find(|r| r.id == db),
                );
                let (Some(a), Some(b)) = (a, b) else { continue };
                // Where a homography holds, the masks must land on each other too: repetitive
                // formwork joints give confident homographies between unrelated photos.
                let agree = match &h_ab {
                    Some(h) => {
                        let forward = agreement(h, a, b, fb.width, fb.height);
                        let back =
                            inverse(h).and_then(|hi| agreement(&hi, b, a, fa.width, fa.height));
                        match (forward, back) {
                            (None, None) => None,
                            (f, b) => Some(f.unwrap_or(0.0).max(b.unwrap_or(0.0))),
                        }
                    }
                    None => None,
                };
                if agree.is_some_and(|g| g < cfg.min_agreement) {
                    continue;
                }
                result
                    .defects
                    .push(((da, image_id), (db, c.image_id), n as i64, agree));
            }
        }
        out.push(result);
    }
    Ok(out)
}

#[async_trait]
impl TaskHandler for Match {
    fn kind(&self) -> &'static str {
        MATCH
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let queue = &ctx.queue;
        let image_id = task
            .image_id
            .ok_or_else(|| TaskError::Input("match task without an image".into()))?;
        let Some(image) = images::get(&queue.pool, image_id).await? else {
            let tx = ctx.begin().await?;
            return ctx.succeed(tx, task).await;
        };
        if image.indexed_at.is_none() {
            return Err(TaskError::Transient("the photo is not indexed yet".into()));
        }
        let read = |id: i64| {
            let path = queue.blobs.features_path(id);
            async move { tokio::fs::read(&path).await }
        };
        let own = read(image_id)
            .await
            .map_err(|e| TaskError::Transient(format!("reading features: {e}")))?;
        let own_defects = defects_of(detections::for_image(&queue.pool, image_id).await?);
        // Pairs with the photos whose inputs changed before this one's; among those, the ones
        // retrieval ranks as candidates, and any matched before (their old result is stale now).
        let older = images::changed_before(&queue.pool, &image).await?;
        let mut chosen = choose(queue, &image, &older).await?;
        for other in matches::paired_with(&queue.pool, image_id).await? {
            if older.iter().any(|o| o.id == other) && !chosen.iter().any(|c| c.0 == other) {
                chosen.push((other, None, None));
            }
        }
        let mut candidates = Vec::new();
        for (other, s_sift, s) in chosen {
            let Ok(features) = read(other).await else {
                continue;
            };
            let defects = defects_of(detections::for_image(&queue.pool, other).await?);
            candidates.push(Candidate {
                image_id: other,
                features,
                defects,
                s_sift,
                s,
            });
        }
        let others: Vec<i64> = candidates.iter().map(|c| c.image_id).collect();
        let cfg = queue.config.matching.clone();
        let results = queue
            .cpu
            .run(move || pair_all(image_id, &own, &own_defects, &candidates, &cfg))
            .await
            .map_err(|e| TaskError::Transient(format!("match worker: {e}")))?
            .map_err(TaskError::Input)?;

        let mut tx = ctx.begin().await?;
        matches::clear_pairs(&mut tx, image_id, &others).await?;
        for r in &results {
            matches::insert_overlap(&mut tx, image.asset_id, &r.overlap).await?;
            for &(a, b, n, agree) in &r.defects {
                matches::insert_defect_match(&mut tx, image.asset_id, a, b, n, agree).await?;
            }
        }
        images::set_stage(&mut tx, image_id, Stage::Matched).await?;
        let mut chains = queue.new_task(CHAINS);
        chains.asset_id = Some(image.asset_id);
        tasks::enqueue_once(&mut tx, &chains).await?;
        ctx.succeed(tx, task).await
    }
}

//! `match`: pairs a photo with the asset's other photos, verifies each pair geometrically and
//! turns verified keypoint matches inside same-class detections into defect matches.

use std::collections::HashMap;

use async_trait::async_trait;

use super::chaining::{closure_rule, verified_edges};
use super::{
    regions, TaskContext, TaskError, TaskHandler, CHAINS, MATCH, MATCH_PAIRS, NOT_DEFECTS,
};
use crate::config::MatchingConfig;
use crate::index::bow::{cosine, Bag, Weights};
use crate::index::closure::{worth_matching, Region};
use crate::index::placement::Placement;
use crate::index::{candidates, fused, Photo, Ranking};
use crate::store::detections::{self, Detection};
use crate::store::images::{self, Stage};
use crate::store::matches::{self, NewOverlap, PointPair};
use crate::store::tasks::{self, Task};
use crate::vision::descriptor;
use crate::vision::features::{working_scale, Features};
use crate::vision::geometry::inverse;
use crate::vision::matching::{
    guided_matches, mutual_matches, verify, Index, MatchSettings, Model, Verified,
};
use crate::vision::votes::{agreement, votes};

pub struct Match;

struct Candidate {
    scores: Scores,
    features: Vec<u8>,
    defects: Vec<Detection>,
}

/// A chosen photo and its retrieval scores.
struct Scores {
    image_id: i64,
    s_sift: Option<f64>,
    s_cnn: Option<f64>,
    s: Option<f64>,
}

fn place(i: &images::Image) -> Photo {
    Photo {
        id: i.id,
        survey_id: i.survey_id,
        order: (i.captured_at.clone(), i.id),
        gps: i.gps_lat.zip(i.gps_lon),
        s_sift: None,
        s_cnn: None,
    }
}

/// `others` as retrieval sees them from `image`: S_SIFT (bags of words) and S_CNN.
async fn scored(
    queue: &crate::queue::Queue,
    image: &images::Image,
    others: &[images::Image],
) -> Result<Vec<Photo>, TaskError> {
    let bags: HashMap<i64, Bag> = matches::words(&queue.pool, image.asset_id)
        .await?
        .into_iter()
        .filter_map(|(id, bytes)| Bag::decode(&bytes).map(|b| (id, b)))
        .collect();
    let weights = Weights::new(bags.values());
    let mine = bags.get(&image.id).map(|b| weights.vector(b));
    let cnn: HashMap<i64, Vec<f32>> = matches::descriptors(&queue.pool, image.asset_id)
        .await?
        .into_iter()
        .map(|(id, bytes)| (id, descriptor::decode(&bytes)))
        .collect();
    let my_cnn = cnn.get(&image.id);
    Ok(others
        .iter()
        .map(|i| Photo {
            s_sift: mine
                .as_ref()
                .zip(bags.get(&i.id))
                .map(|(m, b)| cosine(m, &weights.vector(b))),
            s_cnn: my_cnn
                .zip(cnn.get(&i.id))
                .and_then(|(m, o)| descriptor::similarity(m, o)),
            ..place(i)
        })
        .collect())
}

/// Retrieval: the earlier-indexed photos worth matching with `image`, with their scores.
async fn choose(
    queue: &crate::queue::Queue,
    image: &images::Image,
    earlier: &[images::Image],
) -> Result<Vec<Scores>, TaskError> {
    let cfg = &queue.config.matching;
    // Scores only for the photos that can be chosen; the survey gives the capture sequence.
    let others = scored(queue, image, earlier).await?;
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
    let by_id: HashMap<i64, &Photo> = others.iter().map(|o| (o.id, o)).collect();
    // In retrieval's order: the likeliest to verify first (they place the photo).
    Ok(keep
        .iter()
        .filter_map(|id| by_id.get(id))
        .map(|o| Scores {
            image_id: o.id,
            s_sift: o.s_sift,
            s_cnn: o.s_cnn,
            s: fused(o.s_sift, o.s_cnn, cfg.alpha),
        })
        .collect())
}

/// A defect match found in a pair: (detection, image) at each end, votes, mask agreement and
/// the keypoint matches that voted.
type Found = ((i64, i64), (i64, i64), i64, Option<f64>, Vec<PointPair>);

/// At most this many inliers of a pair are kept for drawing, evenly spread over all of them.
const DRAWN_INLIERS: usize = 300;

fn point_pairs(
    a: &Features,
    b: &Features,
    matches: &[(usize, usize)],
    cap: usize,
) -> Vec<PointPair> {
    let step = matches.len().div_ceil(cap.max(1)).max(1);
    matches
        .iter()
        .step_by(step)
        .map(|&(i, j)| {
            let (ka, kb) = (a.keypoints[i], b.keypoints[j]);
            [ka.x, ka.y, kb.x, kb.y]
        })
        .collect()
}

struct PairResult {
    overlap: NewOverlap,
    defects: Vec<Found>,
}

fn defects_of(dets: Vec<Detection>) -> Vec<Detection> {
    dets.into_iter()
        .filter(|d| !NOT_DEFECTS.contains(&d.class.as_str()))
        .collect()
}

/// The paper's rule, for comparison: the ratio-test matches themselves, no model.
fn unverified(tentative: &[(usize, usize)], min_matches: usize) -> Option<Verified> {
    (tentative.len() >= min_matches).then(|| Verified {
        model: Model::Fundamental,
        homography: None,
        inliers: tentative.to_vec(),
        tentative: tentative.len(),
    })
}

fn boxes(dets: &[Detection]) -> Vec<Region> {
    dets.iter()
        .map(|d| {
            let b = [d.bbox_x, d.bbox_y, d.bbox_w, d.bbox_h];
            (d.class.clone(), b.map(|v| v as f64))
        })
        .collect()
}

/// The whole pairing of one photo, on the CPU pool. A `placement` (the asset's verified photos
/// placed in common frames; each pair verified here places the photo too) predicts where a
/// candidate lies. With `skip`, candidates it places in the photo's group are matched only where
/// the closure's rule would try them (the candidates tried first are the likeliest to verify:
/// see `index::candidates`). A pair predicted to overlap that fails plain matching is matched
/// again, guided by the prediction (`matching.guided`).
fn pair_all(
    image_id: i64,
    own: &[u8],
    own_defects: &[Detection],
    candidates: &[Candidate],
    cfg: &MatchingConfig,
    mut placement: Option<Placement>,
    skip: bool,
) -> Result<Vec<PairResult>, String> {
    let fa = Features::decode(own).map_err(|e| e.to_string())?;
    let ra = regions(own_defects, cfg.vote_dilate_px);
    let own_boxes = boxes(own_defects);
    let rule = closure_rule(cfg);
    let settings = MatchSettings {
        ratio: cfg.ratio,
        min_inliers: cfg.min_inliers,
        checks: cfg.flann_checks,
        ..MatchSettings::default()
    };
    let mut ia = Index::new(&fa, settings.checks).map_err(|e| e.to_string())?;
    let mut out = Vec::with_capacity(candidates.len());
    for c in candidates {
        let fb = Features::decode(&c.features).map_err(|e| e.to_string())?;
        let predicted = placement
            .as_ref()
            .and_then(|p| p.between(image_id, c.scores.image_id))
            .and_then(|h| {
                let worth = worth_matching(
                    &h,
                    (fa.width, fa.height),
                    (fb.width, fb.height),
                    &own_boxes,
                    &boxes(&c.defects),
                    &rule,
                )?;
                Some((h, worth))
            });
        if skip && matches!(predicted, Some((_, false))) {
            continue;
        }
        let mut ib = Index::new(&fb, settings.checks).map_err(|e| e.to_string())?;
        let mut tentative = mutual_matches(&fa, &mut ia, &fb, &mut ib, settings.ratio)
            .map_err(|e| e.to_string())?;
        let mut verified = if cfg.verify {
            verify(&fa, &fb, &tentative, &settings).map_err(|e| e.to_string())?
        } else {
            unverified(&tentative, settings.min_inliers)
        };
        if let (None, true, Some((h, true))) = (&verified, cfg.verify && cfg.guided, predicted) {
            // Keypoints are in the photo's pixels; the radius is at the working resolution.
            let radius =
                cfg.guided_radius_px / working_scale(fb.width.max(fb.height), cfg.max_side);
            let guided = guided_matches(&fa, &fb, &h, radius, settings.ratio);
            verified = verify(&fa, &fb, &guided, &settings).map_err(|e| e.to_string())?;
            if verified.is_some() {
                tentative = guided;
            }
        }
        let mut result = PairResult {
            overlap: NewOverlap {
                image_a: image_id,
                image_b: c.scores.image_id,
                s_sift: c.scores.s_sift,
                s_cnn: c.scores.s_cnn,
                s: c.scores.s,
                tentative: tentative.len() as i64,
                inliers: verified.as_ref().map_or(0, |v| v.inliers.len() as i64),
                model: verified
                    .as_ref()
                    .filter(|_| cfg.verify)
                    .map(|v| match v.model {
                        Model::Homography => "homography",
                        Model::Fundamental => "fundamental",
                    }),
                verified: verified.is_some(),
                homography: None,
                points: verified
                    .as_ref()
                    .map(|v| point_pairs(&fa, &fb, &v.inliers, DRAWN_INLIERS))
                    .unwrap_or_default(),
            },
            defects: vec![],
        };
        if let Some(v) = verified {
            // Stored with the pair oriented image_a < image_b.
            let h_ab = v.homography;
            if let (Some(p), Some(h)) = (placement.as_mut(), &h_ab) {
                p.add(image_id, c.scores.image_id, h);
            }
            let stored = if image_id < c.scores.image_id {
                h_ab
            } else {
                h_ab.as_ref().and_then(inverse)
            };
            result.overlap.homography =
                stored.map(|h| serde_json::to_string(&h).unwrap_or_default());
            let rb = regions(&c.defects, cfg.vote_dilate_px);
            for ((da, db), voters) in votes(&fa, &fb, &v.inliers, &ra, &rb) {
                let n = voters.len();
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
                result.defects.push((
                    (da, image_id),
                    (db, c.scores.image_id),
                    n as i64,
                    agree,
                    point_pairs(&fa, &fb, &voters, usize::MAX),
                ));
            }
        }
        out.push(result);
    }
    Ok(out)
}

/// Which photos a match task pairs its photo with.
enum Partners {
    /// Retrieval's candidates among the photos whose inputs changed before this one's, and
    /// any matched before (their old result is stale now).
    Retrieved,
    /// These, and only these (the overlap graph's closure).
    Given(Vec<i64>),
}

#[derive(serde::Deserialize)]
struct PairsPayload {
    pairs: Vec<i64>,
}

#[async_trait]
impl TaskHandler for Match {
    fn kind(&self) -> &'static str {
        MATCH
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        match_photo(ctx, task, Partners::Retrieved).await
    }
}

pub struct MatchPairs;

#[async_trait]
impl TaskHandler for MatchPairs {
    fn kind(&self) -> &'static str {
        MATCH_PAIRS
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let payload: PairsPayload = serde_json::from_str(&task.payload)
            .map_err(|e| TaskError::Input(format!("bad payload: {e}")))?;
        match_photo(ctx, task, Partners::Given(payload.pairs)).await
    }
}

async fn match_photo(ctx: &TaskContext, task: &Task, partners: Partners) -> Result<(), TaskError> {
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
    // Where the verified photos place each other: retrieval's candidates are checked against
    // it (the closure's pairs were chosen that way already), and pairs it predicts to overlap
    // are matched again under the prediction when plain matching fails. Retrieval re-matches
    // the photo, so its old pairs place nothing; the closure's pairs add to them.
    let retrieved = matches!(partners, Partners::Retrieved);
    let m = &queue.config.matching;
    let skip = retrieved && m.skip_placed_apart && m.verify;
    let placement = if skip || (m.guided && m.verify) {
        let mut edges = verified_edges(&queue.pool, image.asset_id).await?;
        if retrieved {
            edges.retain(|e| e.a != image_id && e.b != image_id);
        }
        Some(Placement::new(&edges))
    } else {
        None
    };
    let chosen = match partners {
        Partners::Retrieved => {
            let older = images::changed_before(&queue.pool, &image).await?;
            let mut chosen = choose(queue, &image, &older).await?;
            for other in matches::paired_with(&queue.pool, image_id).await? {
                if older.iter().any(|o| o.id == other)
                    && !chosen.iter().any(|c| c.image_id == other)
                {
                    chosen.push(Scores {
                        image_id: other,
                        s_sift: None,
                        s_cnn: None,
                        s: None,
                    });
                }
            }
            chosen
        }
        Partners::Given(ids) => {
            let mut photos = Vec::new();
            for id in ids {
                if let Some(other) = images::get(&queue.pool, id).await? {
                    if other.asset_id == image.asset_id
                        && other.indexed_at.is_some()
                        && id != image_id
                    {
                        photos.push(other);
                    }
                }
            }
            let alpha = queue.config.matching.alpha;
            scored(queue, &image, &photos)
                .await?
                .into_iter()
                .map(|p| Scores {
                    image_id: p.id,
                    s_sift: p.s_sift,
                    s_cnn: p.s_cnn,
                    s: fused(p.s_sift, p.s_cnn, alpha),
                })
                .collect()
        }
    };
    let mut candidates = Vec::new();
    for scores in chosen {
        let Ok(features) = read(scores.image_id).await else {
            continue;
        };
        let defects = defects_of(detections::for_image(&queue.pool, scores.image_id).await?);
        candidates.push(Candidate {
            scores,
            features,
            defects,
        });
    }
    let others: Vec<i64> = candidates.iter().map(|c| c.scores.image_id).collect();
    let cfg = queue.config.matching.clone();
    let results = queue
        .cpu
        .run(move || {
            pair_all(
                image_id,
                &own,
                &own_defects,
                &candidates,
                &cfg,
                placement,
                skip,
            )
        })
        .await
        .map_err(|e| TaskError::Transient(format!("match worker: {e}")))?
        .map_err(TaskError::Input)?;

    let mut tx = ctx.begin().await?;
    matches::clear_pairs(&mut tx, image_id, &others).await?;
    for r in &results {
        matches::insert_overlap(&mut tx, image.asset_id, &r.overlap).await?;
        for (a, b, n, agree, points) in &r.defects {
            matches::insert_defect_match(&mut tx, image.asset_id, *a, *b, *n, *agree, points)
                .await?;
        }
    }
    images::set_stage(&mut tx, image_id, Stage::Matched).await?;
    let mut chains = queue.new_task(CHAINS);
    chains.asset_id = Some(image.asset_id);
    tasks::enqueue_once(&mut tx, &chains).await?;
    ctx.succeed(tx, task).await
}

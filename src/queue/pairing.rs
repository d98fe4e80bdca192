//! `match`: pairs a photo with the asset's other photos, verifies each pair geometrically and
//! turns verified keypoint matches inside same-class detections into defect matches.

use std::collections::{HashMap, HashSet};

use async_trait::async_trait;

use super::chaining::{closure_rule, verified_edges};
use super::retrieval::{self, place, Scorer, Scores};
use super::{
    covered, regions, TaskContext, TaskError, TaskHandler, CHAINS, MASKED_OUT, MATCH, MATCH_PAIRS,
    NOT_DEFECTS,
};
use crate::config::MatchingConfig;
use crate::index::closure::{worth_matching, Region};
use crate::index::placement::Placement;
use crate::index::Photo;
use crate::store::detections::{self, Detection};
use crate::store::images::{self, Stage};
use crate::store::matches::{self, NewOverlap, PointPair};
use crate::store::tasks::{self, Task};
use crate::vision::features::{working_scale, FeatureError, Features, Working};
use crate::vision::geometry::{inverse, overlap_scale, Mat3};
use crate::vision::matching::{
    guided_matches, mutual_matches, verify, Index, MatchSettings, Model, Verified,
};
use crate::vision::votes::{agreement, votes};

pub struct Match;

/// One end of a pair: its stored features and defects, and what a third try needs to
/// describe it again from the other end's view (its pixels, its rulers to leave out).
struct PairedPhoto {
    features: Vec<u8>,
    defects: Vec<Detection>,
    path: std::path::PathBuf,
    /// Rulers and gauges, turned into masks only when the photo is described again.
    utilities: Vec<Detection>,
}

impl PairedPhoto {
    async fn load(
        queue: &crate::queue::Queue,
        image: &images::Image,
        features: Vec<u8>,
    ) -> Result<Self, TaskError> {
        let (utilities, all): (Vec<Detection>, Vec<Detection>) =
            detections::for_image(&queue.pool, image.id)
                .await?
                .into_iter()
                .partition(|d| MASKED_OUT.contains(&d.class.as_str()));
        Ok(Self {
            features,
            defects: defects_of(all),
            path: queue.blobs.path(&image.sha256),
            utilities,
        })
    }

    /// None (and a warning) when the photo cannot be read: the third try is then skipped.
    fn working(&self, max_side: u32) -> Option<Working> {
        Working::load(&self.path, max_side)
            .map_err(|e| tracing::warn!(path = %self.path.display(), "photo not read for rectified matching: {e}"))
            .ok()
    }

    /// The photo's features as seen from the other end's view (`h` from this photo to the
    /// other, of `size`), rulers left out as at index time.
    fn seen_from(
        &self,
        photo: &Working,
        h: &Mat3,
        size: (u32, u32),
        cfg: &MatchingConfig,
    ) -> Result<Option<Features>, FeatureError> {
        let masked = regions(&self.utilities, cfg.utility_dilate_px);
        let keep = |x: f32, y: f32| !covered(&masked, x, y);
        photo.features_seen_from(h, size, cfg.features(), keep)
    }
}

struct Candidate {
    scores: Scores,
    photo: PairedPhoto,
}

/// Retrieval: the earlier-indexed photos worth matching with `image`, with their scores. With
/// `matching.retrieval_both_ways`, also each earlier photo that would choose `image` among all
/// the photos it can see now. Retrieval is not symmetric: of a zoomed pair, one photo may rank
/// the other first while the other ranks it far down (uav75's DSC00553 ranks its 1.5× close-up
/// DSC00560b first, DSC00560b ranks DSC00553 20th), and an earlier photo chose before `image`
/// existed.
async fn choose(
    queue: &crate::queue::Queue,
    image: &images::Image,
    earlier: &[images::Image],
) -> Result<Vec<Scores>, TaskError> {
    let mut db = queue.pool.acquire().await?;
    let scorer = Scorer::load(&mut db, image.asset_id, &queue.config.matching).await?;
    // Scores only for the photos that can be chosen; the survey gives the capture sequence.
    let mut surveys: HashMap<i64, Vec<Photo>> = HashMap::new();
    for survey in earlier.iter().chain([image]).map(|i| i.survey_id) {
        if let std::collections::hash_map::Entry::Vacant(e) = surveys.entry(survey) {
            let photos = images::for_survey(&mut *db, survey).await?;
            e.insert(photos.iter().map(place).collect());
        }
    }
    let ranking = retrieval::ranking(&queue.config.matching);
    let mut chosen = scorer.choose(image, earlier, &surveys[&image.survey_id], &ranking);
    if queue.config.matching.retrieval_both_ways {
        let mut seen: Vec<images::Image> = earlier.to_vec();
        seen.push(image.clone());
        let picked: HashSet<i64> = chosen.iter().map(|s| s.image_id).collect();
        let back: Vec<images::Image> = earlier
            .iter()
            .filter(|a| !picked.contains(&a.id))
            .filter(|a| {
                scorer
                    .choose(a, &seen, &surveys[&a.survey_id], &ranking)
                    .iter()
                    .any(|s| s.image_id == image.id)
            })
            .cloned()
            .collect();
        chosen.extend(scorer.scores(image, &back, ranking.alpha));
    }
    Ok(chosen)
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
/// again under the prediction (`matching.guided`, `matching.rectify`), and so, after the
/// others, is a pair that failed before anything predicted it, once the pairs verified after
/// it place it. Each result says what was known of where its pair lies when it was matched, at
/// least `known` (the closure's pairs were predicted by it): a pair that failed without a
/// prediction is tried again when the closure comes to predict it, and once more on the quiet
/// asset (see `queue::chaining`).
fn pair_all(
    image_id: i64,
    own: &PairedPhoto,
    candidates: &[Candidate],
    cfg: &MatchingConfig,
    mut placement: Option<Placement>,
    skip: bool,
    known: Known,
) -> Result<Vec<PairResult>, String> {
    let fa = Features::decode(&own.features).map_err(|e| e.to_string())?;
    let mut pairing = Pairing {
        image_id,
        own,
        own_boxes: boxes(&own.defects),
        own_regions: regions(&own.defects, cfg.vote_dilate_px),
        cfg,
        rule: closure_rule(cfg),
        settings: MatchSettings {
            ratio: cfg.ratio,
            min_inliers: cfg.min_inliers,
            checks: cfg.flann_checks,
            ..MatchSettings::default()
        },
        working: None,
    };
    let mut ia = Index::new(&fa, pairing.settings.checks).map_err(|e| e.to_string())?;
    // (candidate, its features, what matching came to, whether the placement predicted it)
    let mut tried: Vec<(&Candidate, Features, Tried, bool)> = Vec::with_capacity(candidates.len());
    for c in candidates {
        let fb = Features::decode(&c.photo.features).map_err(|e| e.to_string())?;
        let predicted = pairing.predict(placement.as_ref(), &fa, c, &fb);
        if skip && matches!(predicted, Some((_, false))) {
            continue;
        }
        let mut ib = Index::new(&fb, pairing.settings.checks).map_err(|e| e.to_string())?;
        let tentative =
            mutual_matches(&fa, &mut ia, &fb, &mut ib, cfg.ratio).map_err(|e| e.to_string())?;
        let verified = if cfg.verify {
            verify(&fa, &fb, &tentative, &pairing.settings).map_err(|e| e.to_string())?
        } else {
            unverified(&tentative, cfg.min_inliers)
        };
        let mut t = Tried {
            tentative,
            verified,
            a: None,
            b: None,
        };
        if let (None, Some((h, true))) = (&t.verified, predicted) {
            if let Some(again) = pairing.again(&fa, &fb, c, &h)? {
                t = again;
            }
        }
        t.place(placement.as_mut(), image_id, c.scores.image_id);
        tried.push((c, fb, t, predicted.is_some()));
    }
    // Pairs that failed before the placement knew where they lie: the pairs verified since may
    // place them now.
    for (c, fb, t, was_predicted) in &mut tried {
        if t.verified.is_some() || *was_predicted {
            continue;
        }
        let Some((h, worth)) = pairing.predict(placement.as_ref(), &fa, c, fb) else {
            continue;
        };
        *was_predicted = true;
        if worth {
            if let Some(again) = pairing.again(&fa, fb, c, &h)? {
                *t = again;
                t.place(placement.as_mut(), image_id, c.scores.image_id);
            }
        }
    }
    Ok(tried
        .into_iter()
        .map(|(c, fb, t, predicted)| {
            let here = if predicted {
                Known::Predicted
            } else {
                Known::Nothing
            };
            pairing.result(&fa, c, fb, t, known.max(here))
        })
        .collect())
}

/// What matching a pair came to: its tentative matches and verdict, and the features they
/// index where an end was described again from the other's view.
struct Tried {
    tentative: Vec<(usize, usize)>,
    verified: Option<Verified>,
    a: Option<Features>,
    b: Option<Features>,
}

impl Tried {
    /// A verified homography places the pair for the pairs after it.
    fn place(&self, placement: Option<&mut Placement>, a: i64, b: i64) {
        let Some(v) = &self.verified else { return };
        if let (Some(p), Some(h)) = (placement, &v.homography) {
            p.add(a, b, h, v.inliers.len() as i64);
        }
    }
}

/// One photo's pairing: what every pair shares.
struct Pairing<'a> {
    image_id: i64,
    own: &'a PairedPhoto,
    own_boxes: Vec<Region>,
    /// The photo's defects as masks, for the votes.
    own_regions: Vec<crate::vision::votes::Region>,
    cfg: &'a MatchingConfig,
    rule: crate::index::closure::Closure,
    settings: MatchSettings,
    /// The photo's pixels, read once, when a pair is first described from the other's view.
    working: Option<Option<Working>>,
}

impl Pairing<'_> {
    /// Where the placement puts the candidate (photo to candidate), and whether it is worth
    /// matching there by the closure's rule.
    fn predict(
        &self,
        placement: Option<&Placement>,
        fa: &Features,
        c: &Candidate,
        fb: &Features,
    ) -> Option<(Mat3, bool)> {
        let h = placement?.between(self.image_id, c.scores.image_id)?;
        let worth = worth_matching(
            &h,
            (fa.width, fa.height),
            (fb.width, fb.height),
            &self.own_boxes,
            &boxes(&c.photo.defects),
            &self.rule,
        )?;
        Some((h, worth))
    }

    /// A pair predicted to overlap (`h`) that plain matching did not verify, matched again:
    /// guided by the prediction, then (`rectify`) with one end described from the other's
    /// view. None when neither verifies.
    fn again(
        &mut self,
        fa: &Features,
        fb: &Features,
        c: &Candidate,
        h: &Mat3,
    ) -> Result<Option<Tried>, String> {
        let cfg = self.cfg;
        if !(cfg.verify && cfg.guided) {
            return Ok(None);
        }
        // Keypoints are in the photo's pixels; the radius is at the working resolution.
        let radius = cfg.guided_radius_px / working_scale(fb.width.max(fb.height), cfg.max_side);
        let guided = guided_matches(fa, fb, h, radius, cfg.ratio);
        if let Some(v) = verify(fa, fb, &guided, &self.settings).map_err(|e| e.to_string())? {
            return Ok(Some(Tried {
                tentative: guided,
                verified: Some(v),
                a: None,
                b: None,
            }));
        }
        if !cfg.rectify {
            return Ok(None);
        }
        self.described(fa, fb, c, h, radius)
            .map_err(|e| e.to_string())
    }

    /// The third try: the end that sees the overlap finer is warped by the prediction `h_ab`
    /// into the other's view and described there (so the warp shrinks, never enlarges), then
    /// matched guided and verified as usual. The photo's own pixels are read once per task.
    fn described(
        &mut self,
        fa: &Features,
        fb: &Features,
        c: &Candidate,
        h_ab: &Mat3,
        radius: f64,
    ) -> Result<Option<Tried>, FeatureError> {
        let cfg = self.cfg;
        let size = |f: &Features| (f64::from(f.width), f64::from(f.height));
        let working_px = |f: &Features| working_scale(f.width.max(f.height), cfg.max_side);
        let Some(scale) = overlap_scale(h_ab, size(fa), size(fb)) else {
            return Ok(None);
        };
        // Above 1, b's working pixels are finer than a's over the overlap: b is warped.
        let b_finer = scale * (working_px(fb) / working_px(fa)).powi(2) > 1.0;
        let described = if b_finer {
            let (Some(h_ba), Some(photo)) = (inverse(h_ab), c.photo.working(cfg.max_side)) else {
                return Ok(None);
            };
            c.photo
                .seen_from(&photo, &h_ba, (fa.width, fa.height), cfg)?
        } else {
            let own = self.own;
            let Some(photo) = self
                .working
                .get_or_insert_with(|| own.working(cfg.max_side))
            else {
                return Ok(None);
            };
            own.seen_from(photo, h_ab, (fb.width, fb.height), cfg)?
        };
        let Some(fr) = described else {
            return Ok(None);
        };
        let (a, b) = if b_finer { (fa, &fr) } else { (&fr, fb) };
        let tentative = guided_matches(a, b, h_ab, radius, cfg.ratio);
        let Some(verified) = verify(a, b, &tentative, &self.settings)? else {
            return Ok(None);
        };
        let (a, b) = if b_finer {
            (None, Some(fr))
        } else {
            (Some(fr), None)
        };
        Ok(Some(Tried {
            tentative,
            verified: Some(verified),
            a,
            b,
        }))
    }

    /// The pair's overlap row and the defect matches its verified keypoint matches vote for.
    fn result(
        &self,
        fa: &Features,
        c: &Candidate,
        fb: Features,
        t: Tried,
        predicted: Known,
    ) -> PairResult {
        let cfg = self.cfg;
        let image_id = self.image_id;
        let fa = t.a.as_ref().unwrap_or(fa);
        let fb = t.b.unwrap_or(fb);
        let verified = t.verified;
        let mut result = PairResult {
            overlap: NewOverlap {
                image_a: image_id,
                image_b: c.scores.image_id,
                s_sift: c.scores.s_sift,
                s_cnn: c.scores.s_cnn,
                s: c.scores.s,
                tentative: t.tentative.len() as i64,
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
                    .map(|v| point_pairs(fa, &fb, &v.inliers, DRAWN_INLIERS))
                    .unwrap_or_default(),
                predicted: predicted as i64,
            },
            defects: vec![],
        };
        let Some(v) = verified else {
            return result;
        };
        // Stored with the pair oriented image_a < image_b.
        let h_ab = v.homography;
        let stored = if image_id < c.scores.image_id {
            h_ab
        } else {
            h_ab.as_ref().and_then(inverse)
        };
        result.overlap.homography = stored.map(|h| serde_json::to_string(&h).unwrap_or_default());
        let ra = &self.own_regions;
        let rb = regions(&c.photo.defects, cfg.vote_dilate_px);
        for ((da, db), voters) in votes(fa, &fb, &v.inliers, ra, &rb) {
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
                    let back = inverse(h).and_then(|hi| agreement(&hi, b, a, fa.width, fa.height));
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
                point_pairs(fa, &fb, &voters, usize::MAX),
            ));
        }
        result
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

/// Which photos a match task pairs its photo with.
enum Partners {
    /// Retrieval's candidates among the photos whose inputs changed before this one's, and
    /// any matched before (their old result is stale now).
    Retrieved,
    /// These, and only these (the overlap graph's closure), and whether this is their last try
    /// (under the quiet asset's placement).
    Given(Vec<i64>, bool),
}

#[derive(serde::Deserialize)]
struct PairsPayload {
    pairs: Vec<i64>,
    #[serde(default)]
    last: bool,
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
        match_photo(ctx, task, Partners::Given(payload.pairs, payload.last)).await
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
    let own = PairedPhoto::load(queue, &image, own).await?;
    let m = &queue.config.matching;
    // Where the verified photos place each other: retrieval's candidates are checked against
    // it (the closure's pairs were chosen that way already), and pairs it predicts to overlap
    // are matched again under the prediction when plain matching fails. Retrieval re-matches
    // the photo, so its old pairs place nothing; the closure's pairs add to them.
    let retrieved = matches!(partners, Partners::Retrieved);
    // What each pair's row says at least of how it was matched (see `pair_all`).
    let known = match partners {
        Partners::Retrieved => Known::Nothing,
        Partners::Given(_, false) => Known::Predicted,
        Partners::Given(_, true) => Known::Last,
    };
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
    // The chosen photos, and the rows they were chosen from (for their files and detections).
    let (chosen, rows): (Vec<Scores>, Vec<images::Image>) = match partners {
        Partners::Retrieved => {
            let older = images::changed_before(&queue.pool, &image).await?;
            let mut chosen = choose(queue, &image, &older).await?;
            for other in matches::paired_with(&queue.pool, image_id).await? {
                if older.iter().any(|o| o.id == other)
                    && !chosen.iter().any(|c| c.image_id == other)
                {
                    chosen.push(Scores::unscored(other));
                }
            }
            (chosen, older)
        }
        Partners::Given(ids, _) => {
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
            let mut db = queue.pool.acquire().await?;
            let scorer = Scorer::load(&mut db, image.asset_id, &queue.config.matching).await?;
            let chosen = scorer.scores(&image, &photos, queue.config.matching.alpha);
            (chosen, photos)
        }
    };
    let rows: HashMap<i64, images::Image> = rows.into_iter().map(|i| (i.id, i)).collect();
    let mut candidates = Vec::new();
    for scores in chosen {
        let Ok(features) = read(scores.image_id).await else {
            continue;
        };
        let Some(other) = rows.get(&scores.image_id) else {
            continue;
        };
        let photo = PairedPhoto::load(queue, other, features).await?;
        candidates.push(Candidate { scores, photo });
    }
    let others: Vec<i64> = candidates.iter().map(|c| c.scores.image_id).collect();
    let cfg = queue.config.matching.clone();
    let results = queue
        .cpu
        .run(move || pair_all(image_id, &own, &candidates, &cfg, placement, skip, known))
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::closure::Edge;
    use crate::simulate::camera::{Camera, View};
    use crate::simulate::render;
    use crate::simulate::surface::Scene;
    use crate::vision::features::extract;
    use crate::vision::geometry::{mul, Mat3};

    /// These photos are described at OpenCV's contrast threshold: at the service's lower
    /// default the 90-degree pair has enough keypoints to verify plainly, and the tries after
    /// the first would show nothing.
    fn cfg() -> MatchingConfig {
        MatchingConfig {
            contrast_threshold: 0.04,
            ..MatchingConfig::default()
        }
    }

    fn photo(wall: &image::RgbImage, dir: &std::path::Path, id: i64, cam: &Camera) -> PairedPhoto {
        let path = dir.join(format!("{id}.jpg"));
        render::shoot(wall, cam, &path);
        let features = extract(&path, cfg().features(), |_, _| true).unwrap();
        PairedPhoto {
            features: features.encode(),
            defects: vec![],
            path,
            utilities: vec![],
        }
    }

    fn candidate(id: i64, photo: PairedPhoto) -> Candidate {
        Candidate {
            scores: Scores::unscored(id),
            photo,
        }
    }

    /// Photo 1 from 45 degrees on one side, 2 head on, 3 from 45 degrees on the other side
    /// (at `far` from the spot): 1 and 3 are 90 degrees apart, beyond SIFT's descriptors.
    fn three_views(
        dir: &std::path::Path,
        far: f64,
    ) -> (PairedPhoto, Candidate, Candidate, [Mat3; 2]) {
        let wall = Scene::generate(3000, 2000, 4, 1, 5).render(0);
        let view = |tilt: f64, azimuth: f64, distance: f64| {
            let v = View {
                target: (1500.0, 1000.0),
                distance,
                tilt: tilt.to_radians(),
                azimuth,
                roll: 0.0,
            };
            Camera::look_at(800, 600, 1000.0, v)
        };
        let cams = [
            view(45.0, 0.0, 900.0),
            view(0.0, 0.0, 1000.0),
            view(45.0, std::f64::consts::PI, far),
        ];
        let h = |a: usize, b: usize| mul(&cams[b].surface_to_photo(), &cams[a].photo_to_surface());
        (
            photo(&wall, dir, 1, &cams[0]),
            candidate(2, photo(&wall, dir, 2, &cams[1])),
            candidate(3, photo(&wall, dir, 3, &cams[2])),
            [h(0, 1), h(1, 2)],
        )
    }

    fn placed(edges: &[(i64, i64, Mat3)]) -> Option<Placement> {
        let edges: Vec<Edge> = edges
            .iter()
            .map(|&(a, b, h)| Edge {
                a,
                b,
                h: Some(h),
                inliers: 50,
            })
            .collect();
        Some(Placement::new(&edges))
    }

    /// (verified, inliers) of the pair with photo `id`.
    fn verdict(out: &[PairResult], id: i64) -> (bool, i64) {
        out.iter()
            .find(|r| r.overlap.image_b == id)
            .map(|r| (r.overlap.verified, r.overlap.inliers))
            .unwrap()
    }

    #[test]
    fn a_pair_that_failed_before_anything_placed_it_is_matched_again_once_placed() {
        // 2 and 3 are known to overlap; nothing places 1 until its pair with 2 verifies.
        let dir = tempfile::tempdir().unwrap();
        let (own, near, steep, [_, h23]) = three_views(dir.path(), 900.0);
        let cfg = cfg();
        let run = |candidates: &[Candidate], known: Known| {
            pair_all(
                1,
                &own,
                candidates,
                &cfg,
                placed(&[(2, 3, h23)]),
                false,
                known,
            )
            .unwrap()
        };
        let predicted = |out: &[PairResult], id: i64| {
            out.iter()
                .find(|r| r.overlap.image_b == id)
                .map(|r| r.overlap.predicted)
        };
        // Alone, the steep pair fails: nothing predicts it, and its row says so (the closure
        // tries it again once it predicts it) unless the closure asked for it.
        let alone = run(std::slice::from_ref(&steep), Known::Nothing);
        assert!(!verdict(&alone, 3).0, "the steep pair verifies plainly");
        assert_eq!(predicted(&alone, 3), Some(0));
        let asked = run(std::slice::from_ref(&steep), Known::Predicted);
        assert_eq!(predicted(&asked, 3), Some(1));
        let last = run(std::slice::from_ref(&steep), Known::Last);
        assert_eq!(predicted(&last, 3), Some(2));
        // Tried first, it fails too; then the pair with 2 places 1, and it is tried again.
        let both = run(&[steep, near], Known::Nothing);
        assert!(verdict(&both, 2).0, "the head-on pair verifies plainly");
        assert!(
            verdict(&both, 3).0,
            "the steep pair is not matched again once placed"
        );
        assert_eq!(predicted(&both, 3), Some(1));
    }

    #[test]
    fn a_steep_pair_the_placement_predicts_is_described_from_the_other_view() {
        // Everything is placed: 1~2 and 2~3 are known. Guided by the prediction, the steep
        // pair's own descriptors still do not match (measured: no inliers); described from
        // the other photo's view they do (26).
        let dir = tempfile::tempdir().unwrap();
        let (own, _, steep, [h12, h23]) = three_views(dir.path(), 1200.0);
        let run = |rectify: bool| {
            let cfg = MatchingConfig { rectify, ..cfg() };
            let placement = placed(&[(1, 2, h12), (2, 3, h23)]);
            let out = pair_all(
                1,
                &own,
                std::slice::from_ref(&steep),
                &cfg,
                placement,
                false,
                Known::Nothing,
            );
            verdict(&out.unwrap(), 3)
        };
        let (guided, _) = run(false);
        assert!(!guided, "guided alone, the steep pair verifies");
        let (rectified, inliers) = run(true);
        assert!(
            rectified,
            "described from the other view, the steep pair does not verify"
        );
        assert!(inliers >= 15);
        // From photo 3's side the candidate (1, nearer the spot) is the finer end: it is the
        // one described from the other's view, with the same outcome.
        let (photo_1, _, mut candidate_1, _) = three_views(dir.path(), 1200.0);
        let photo_3 = std::mem::replace(&mut candidate_1.photo, photo_1);
        candidate_1.scores.image_id = 1;
        let placement = placed(&[(1, 2, h12), (2, 3, h23)]);
        let cfg = cfg();
        let out = pair_all(
            3,
            &photo_3,
            &[candidate_1],
            &cfg,
            placement,
            false,
            Known::Nothing,
        );
        let (verified, from_3) = verdict(&out.unwrap(), 1);
        assert!(
            verified,
            "described from photo 3's view, photo 1 does not verify"
        );
        assert!(from_3 >= 15);
    }
}

//! The pairing of one photo with its candidates, pure of storage: features matched, pairs
//! verified geometrically (tried again guided and described from the other's view where a
//! placement predicts them), and verified keypoint matches inside same-class detections turned
//! into defect matches. The `match` and `match_pairs` tasks (`match_photo.rs`) load what it
//! needs and store what it finds.

use super::close_graph::closure_rule;
use super::retrieval::Scores;
use super::{covered, regions, NOT_DEFECTS};
use crate::config::MatchingConfig;
use crate::overlaps::closure::{worth_matching, Region};
use crate::overlaps::placement::Placement;
use crate::store::detections::Detection;
use crate::store::matches::{Known, NewOverlap, PointPair};
use trestle_vision::features::{working_scale, FeatureError, Features, Working};
use trestle_vision::geometry::{inverse, overlap_scale, Mat3};
use trestle_vision::matching::{
    guided_matches, mutual_matches, verify, Index, MatchSettings, Model, Verified,
};
use trestle_vision::votes::{agreement, boxes_meet, votes};

/// One end of a pair: its stored features and defects, and what a third try needs to
/// describe it again from the other end's view (its pixels, its rulers to leave out).
pub(super) struct PairedPhoto {
    pub(super) features: Vec<u8>,
    pub(super) defects: Vec<Detection>,
    /// The photo as a file on this machine; an error skips the third try (with a warning).
    pub(super) photo: std::io::Result<crate::store::blobs::LocalFile>,
    /// Rulers and gauges, turned into masks only when the photo is described again.
    pub(super) utilities: Vec<Detection>,
}

impl PairedPhoto {
    /// None (and a warning) when the photo cannot be read: the third try is then skipped.
    pub(super) fn working(&self, max_side: u32) -> Option<Working> {
        let file = self
            .photo
            .as_ref()
            .map_err(|e| tracing::warn!("photo not read for rectified matching: {e}"))
            .ok()?;
        Working::load(file.path(), max_side)
            .map_err(|e| tracing::warn!(path = %file.path().display(), "photo not read for rectified matching: {e}"))
            .ok()
    }

    /// The photo's features as seen from the other end's view (`h` from this photo to the
    /// other, of `size`), rulers left out as at index time.
    pub(super) fn seen_from(
        &self,
        photo: &Working,
        h: &Mat3,
        size: (u32, u32),
        cfg: &MatchingConfig,
    ) -> Result<Option<Features>, FeatureError> {
        let masked = regions(&self.utilities, cfg.features.utility_dilate_px);
        let keep = |x: f32, y: f32| !covered(&masked, x, y);
        photo.features_seen_from(h, size, cfg.features(), keep)
    }
}

pub(super) struct Candidate {
    pub(super) scores: Scores,
    pub(super) photo: PairedPhoto,
}

/// A defect match found in a pair: (detection, image) at each end, votes, mask agreement and
/// the keypoint matches that voted.
pub(super) type Found = ((i64, i64), (i64, i64), i64, Option<f64>, Vec<PointPair>);

/// At most this many inliers of a pair are kept for drawing, evenly spread over all of them.
pub(super) const DRAWN_INLIERS: usize = 300;

pub(super) fn point_pairs(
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

pub(super) struct PairResult {
    pub(super) overlap: NewOverlap,
    pub(super) defects: Vec<Found>,
}

pub(super) fn defects_of(dets: Vec<Detection>) -> Vec<Detection> {
    dets.into_iter()
        .filter(|d| !NOT_DEFECTS.contains(&d.class.as_str()))
        .collect()
}

/// The paper's rule, for comparison: the ratio-test matches themselves, no model.
pub(super) fn unverified(tentative: &[(usize, usize)], min_matches: usize) -> Option<Verified> {
    (tentative.len() >= min_matches).then(|| Verified {
        model: Model::Fundamental,
        homography: None,
        inliers: tentative.to_vec(),
        tentative: tentative.len(),
    })
}

pub(super) fn boxes(dets: &[Detection]) -> Vec<Region> {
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
/// see `overlaps::candidates`). A pair predicted to overlap that fails plain matching is matched
/// again under the prediction (`matching.closure.guided`, `matching.closure.rectify`), and so, after the
/// others, is a pair that failed before anything predicted it, once the pairs verified after
/// it place it. Each result says what was known of where its pair lies when it was matched, at
/// least `known` (the closure's pairs were predicted by it): a pair that failed without a
/// prediction is tried again when the closure comes to predict it, and once more on the quiet
/// asset (see `jobs::chains`).
pub(super) fn pair_all(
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
        own_regions: regions(&own.defects, cfg.verify.vote_dilate_px),
        cfg,
        rule: closure_rule(cfg),
        settings: MatchSettings {
            ratio: cfg.verify.ratio,
            min_inliers: cfg.verify.min_inliers,
            checks: cfg.verify.flann_checks,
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
        let tentative = mutual_matches(&fa, &mut ia, &fb, &mut ib, cfg.verify.ratio)
            .map_err(|e| e.to_string())?;
        let verified = if cfg.verify.geometric {
            verify(&fa, &fb, &tentative, &pairing.settings).map_err(|e| e.to_string())?
        } else {
            unverified(&tentative, cfg.verify.min_inliers)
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
pub(super) struct Tried {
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
pub(super) struct Pairing<'a> {
    image_id: i64,
    own: &'a PairedPhoto,
    own_boxes: Vec<Region>,
    /// The photo's defects as masks, for the votes.
    own_regions: Vec<trestle_vision::votes::Region>,
    cfg: &'a MatchingConfig,
    rule: crate::overlaps::closure::Closure,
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
        if !(cfg.verify.geometric && cfg.closure.guided) {
            return Ok(None);
        }
        // Keypoints are in the photo's pixels; the radius is at the working resolution.
        let radius = cfg.closure.guided_radius_px
            / working_scale(fb.width.max(fb.height), cfg.features.max_side);
        let guided = guided_matches(fa, fb, h, radius, cfg.verify.ratio);
        if let Some(v) = verify(fa, fb, &guided, &self.settings).map_err(|e| e.to_string())? {
            return Ok(Some(Tried {
                tentative: guided,
                verified: Some(v),
                a: None,
                b: None,
            }));
        }
        if !cfg.closure.rectify {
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
        let working_px = |f: &Features| working_scale(f.width.max(f.height), cfg.features.max_side);
        let Some(scale) = overlap_scale(h_ab, size(fa), size(fb)) else {
            return Ok(None);
        };
        // Above 1, b's working pixels are finer than a's over the overlap: b is warped.
        let b_finer = scale * (working_px(fb) / working_px(fa)).powi(2) > 1.0;
        let described = if b_finer {
            let (Some(h_ba), Some(photo)) = (inverse(h_ab), c.photo.working(cfg.features.max_side))
            else {
                return Ok(None);
            };
            c.photo
                .seen_from(&photo, &h_ba, (fa.width, fa.height), cfg)?
        } else {
            let own = self.own;
            let Some(photo) = self
                .working
                .get_or_insert_with(|| own.working(cfg.features.max_side))
            else {
                return Ok(None);
            };
            own.seen_from(photo, h_ab, (fb.width, fb.height), cfg)?
        };
        let Some(fr) = described else {
            return Ok(None);
        };
        let (a, b) = if b_finer { (fa, &fr) } else { (&fr, fb) };
        let tentative = guided_matches(a, b, h_ab, radius, cfg.verify.ratio);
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
                    .filter(|_| cfg.verify.geometric)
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
        let rb = regions(&c.photo.defects, cfg.verify.vote_dilate_px);
        let agreement_of = |a: &trestle_vision::votes::Region,
                            b: &trestle_vision::votes::Region| {
            let h = h_ab.as_ref()?;
            let forward = agreement(h, a, b, fb.width, fb.height);
            let back = inverse(h).and_then(|hi| agreement(&hi, b, a, fa.width, fa.height));
            match (forward, back) {
                (None, None) => None,
                (f, b) => Some(f.unwrap_or(0.0).max(b.unwrap_or(0.0))),
            }
        };
        let mut voted = votes(fa, &fb, &v.inliers, ra, &rb);
        // A thin or partly drawn crack holds few keypoints: under a homography, masks that
        // land on each other are a match without them (`verify.agreement_alone`).
        if let Some(h) = h_ab.as_ref().filter(|_| cfg.verify.agreement_alone <= 1.0) {
            for a in ra {
                for b in rb
                    .iter()
                    .filter(|b| b.class == a.class && boxes_meet(h, a, b))
                {
                    voted.entry((a.id, b.id)).or_default();
                }
            }
        }
        for ((da, db), voters) in voted {
            let (Some(a), Some(b)) = (
                ra.iter().find(|r| r.id == da),
                rb.iter().find(|r| r.id == db),
            ) else {
                continue;
            };
            let n = voters.len();
            if n < cfg.verify.min_votes && cfg.verify.agreement_alone > 1.0 {
                continue;
            }
            // Where a homography holds, the masks must land on each other too: repetitive
            // formwork joints give confident homographies between unrelated photos.
            let agree = agreement_of(a, b);
            let stands = if n >= cfg.verify.min_votes {
                !agree.is_some_and(|g| g < cfg.verify.min_agreement)
            } else {
                agree.is_some_and(|g| g >= cfg.verify.agreement_alone)
            };
            if !stands {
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

#[cfg(test)]
mod tests;

//! `[matching.*]`: features, retrieval, the overlap graph's closure, and verification.
//! The switches that turn a stage off (`closure.transitive`, `closure.guided`,
//! `verify.geometric`, ...) are what the bench's variants compare; they stay here, with the
//! stage they switch, because the service runs that stage.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// Features, retrieval and defect matching, by stage.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MatchingConfig {
    pub features: FeaturesConfig,
    pub retrieval: RetrievalConfig,
    pub closure: ClosureConfig,
    pub verify: VerifyConfig,
}

impl MatchingConfig {
    /// How the photos' SIFT features are computed.
    pub fn features(&self) -> trestle_vision::features::Settings {
        trestle_vision::features::Settings {
            max_side: self.features.max_side,
            max_features: self.features.max_features,
            contrast: self.features.contrast_threshold,
        }
    }
}

/// The photos' SIFT features (computed once, at index time: a change applies to photos indexed after it).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct FeaturesConfig {
    /// Photos are shrunk to this long side before SIFT.
    pub max_side: u32,
    pub max_features: i32,
    /// SIFT's contrast threshold (OpenCV's default is 0.04): the lower 0.02 keeps the keypoints
    /// of dim, washed-out or low-texture photos. Applies to photos indexed after a change.
    pub contrast_threshold: f64,
    /// Keypoints within this many pixels of a ruler are dropped.
    pub utility_dilate_px: i64,
}

impl Default for FeaturesConfig {
    fn default() -> Self {
        Self {
            max_side: 2000,
            max_features: 6000,
            contrast_threshold: 0.02,
            utility_dilate_px: 8,
        }
    }
}

/// Retrieval: which earlier photos a new photo is matched with.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RetrievalConfig {
    /// The visual vocabulary (see models/VOCABULARY.md); without it every pair is matched.
    pub vocabulary: PathBuf,
    /// Candidates per photo: the `top_k` best by S = alpha·S_SIFT + (1 - alpha)·S_CNN …
    pub top_k: usize,
    pub alpha: f64,
    /// … with at least this S …
    pub min_score: f64,
    /// … plus this many capture-sequence neighbours on each side …
    pub sequence_neighbours: usize,
    /// … plus photos taken within this many metres (EXIF GPS) …
    pub gps_radius_m: f64,
    /// … plus this many photos taken nearest (EXIF GPS) …
    pub gps_nearest: usize,
    /// … plus the best this many by S_zoom: S_CNN of each of four windows of one photo
    /// (`vision::descriptor::REGIONS`) against the other whole, either way, for pairs with a
    /// photo of a hand-held (`manual`) survey. A close-up showing
    /// a part of another photo at 1.5–3× shares too few visual words with it, and too little of
    /// its whole descriptor, to rank in the top k. 0 turns it off, and the windows are then not
    /// described at index time (four more runs of the descriptor model per photo).
    pub zoom_top_k: usize,
    /// S_zoom for every pair, not only pairs with a photo of a hand-held survey (drone
    /// surveys with close-ups). Off by default: a drone survey's candidates are then exactly
    /// those without windows (docs/evaluation.md, "Chosen on validation surveys").
    pub zoom_all_surveys: bool,
    /// Retrieval in both directions: a photo is also matched with each earlier photo that
    /// would now rank it among its own candidates (of a zoomed pair, one photo may rank the
    /// other first while the other ranks it far down).
    pub both_ways: bool,
    /// A photo that verified no pair at all is matched, once no photo waits for retrieval, with
    /// its best this many by S among every photo of the asset (retrieval ranked only those
    /// indexed before it, and nothing places it for the closure). 0 turns it off.
    pub isolated_top_k: usize,
}

impl Default for RetrievalConfig {
    fn default() -> Self {
        Self {
            vocabulary: PathBuf::from("models/vocabulary.bin"),
            top_k: 10,
            alpha: 0.5,
            min_score: 0.0,
            sequence_neighbours: 2,
            gps_radius_m: 0.0,
            gps_nearest: 0,
            zoom_top_k: 3,
            zoom_all_surveys: false,
            both_ways: true,
            isolated_top_k: 30,
        }
    }
}

/// Closing the overlap graph, and the pairs it predicts: matched again guided, rectified, retried.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ClosureConfig {
    /// Also match the pairs that share a verified partner (A~B and B~C: try A~C), until no such
    /// pair is left: the overlap graph is closed, whatever the retrieval missed …
    pub transitive: bool,
    /// … where the homographies through the partner predict at least this overlap (of the
    /// smaller footprint) …
    pub transitive_min_overlap: f64,
    /// … or, with no homography to predict from, with this many verified partners in common.
    pub transitive_common: usize,
    /// … or with a smaller predicted overlap that carries a defect of one photo onto a defect
    /// of the same class in the other (where defect matches come from).
    pub transitive_defects: bool,
    /// The closure stops once the asset has matched this many pairs per drone photo (a little
    /// over `top_k`: at exactly k·N the closure waits for the last photos and loses recall) …
    pub max_pairs_per_photo: usize,
    /// … and per hand-held photo (these cluster on the defects, many views of one crack, and
    /// need more pairs); the likeliest pairs (most verified partners in common) come first.
    pub max_pairs_per_hand_held_photo: usize,
    /// Skip retrieval's candidates that the verified homographies already place apart (by
    /// the closure's rule above): the photo is placed by the pairs it verifies, in order.
    pub skip_placed_apart: bool,
    /// A pair the verified photos place overlapping that fails plain matching is matched again
    /// guided by that placement: each keypoint is compared only with the other photo's keypoints
    /// within `guided_radius_px` of where the placement puts it (working-resolution pixels).
    pub guided: bool,
    pub guided_radius_px: f64,
    /// A predicted pair that guided matching does not verify either is matched a third time:
    /// the photo is warped into the other's view by the prediction and described there, so a
    /// strong change of viewpoint or scale no longer changes the descriptors (then guided and
    /// verified as usual). Costs one SIFT run per such pair.
    pub rectify: bool,
    /// A pair that failed while nothing predicted where it lies (its photos not placed yet) is
    /// matched once more, guided and described as above, when the closure comes to predict it
    /// worth matching (through a verified partner the two share).
    pub retry_predicted: bool,
    /// Once the asset is quiet and the closure asks for nothing more, a pair that failed under
    /// a prediction is matched a last time where the closure predicts it from everything
    /// verified by then (needs `retry_predicted`).
    pub last_tries: bool,
}

impl Default for ClosureConfig {
    fn default() -> Self {
        Self {
            transitive: true,
            transitive_min_overlap: 0.15,
            transitive_common: 3,
            transitive_defects: true,
            max_pairs_per_photo: 12,
            max_pairs_per_hand_held_photo: 20,
            skip_placed_apart: true,
            guided: true,
            guided_radius_px: 50.0,
            rectify: true,
            retry_predicted: true,
            last_tries: true,
        }
    }
}

/// Pairwise matching and verification, and the defect matches a verified pair yields.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct VerifyConfig {
    /// Lowe's ratio test.
    pub ratio: f32,
    /// FLANN's search effort: k-d tree leaves examined per descriptor (OpenCV's default is 32).
    pub flann_checks: i32,
    /// A photo pair needs this many geometric inliers to count as overlapping.
    pub min_inliers: usize,
    /// Geometric verification (MAGSAC homography / fundamental matrix) and mask agreement.
    /// Off is the paper's rule, kept for comparison: every ratio-test match votes.
    pub geometric: bool,
    /// Keypoint matches within this many pixels of a detection vote for it (thin cracks).
    pub vote_dilate_px: i64,
    /// A detection pair needs this many votes to be a defect match.
    pub min_votes: usize,
    /// Under a homography, this fraction of one mask must land on the other.
    pub min_agreement: f64,
    /// Under a homography, a same-class detection pair with fewer than `min_votes` votes is
    /// still a defect match where this fraction of one mask lands on the other: a thin or
    /// partly drawn crack holds few keypoints. Above 1: votes only.
    pub agreement_alone: f64,
}

impl Default for VerifyConfig {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            flann_checks: 32,
            min_inliers: 15,
            geometric: true,
            vote_dilate_px: 10,
            min_votes: 3,
            min_agreement: 0.5,
            agreement_alone: 0.8,
        }
    }
}

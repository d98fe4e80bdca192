//! Layered configuration: defaults < TOML file < `TRESTLE_*` environment < command-line flags.

use std::path::{Path, PathBuf};

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{Deserialize, Serialize};
use trestle_core::machine::cores;
pub use trestle_vision::onnx::ExecutionProvider;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Address the HTTP server binds (`127.0.0.1:0` picks a free port).
    pub listen: String,
    /// SQLite database, blobs and thumbnails live here.
    pub data_dir: PathBuf,
    /// Log lines as JSON objects instead of text.
    pub log_json: bool,
    /// `tracing` filter, e.g. `info` or `trestle=debug,tower_http=info`.
    pub log_level: String,
    pub models: ModelsConfig,
    pub limits: Limits,
    pub queue: QueueConfig,
    pub rate_limit: RateLimit,
    pub matching: MatchingConfig,
    pub detection: DetectionConfig,
}

/// Running the detection models (task `detect`, surveys with `detection: model`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DetectionConfig {
    /// Tile side in pixels; 0 uses each model's native input size (`input_size`).
    pub tile: u32,
    /// Pixels that neighbouring tiles share; predictions are blended across them.
    pub overlap: u32,
    /// Where every model runs: `cpu`, or `cuda` where the ONNX Runtime library has its CUDA
    /// provider and a GPU answers (otherwise the CPU, with a warning at start-up; `/readyz`
    /// says which).
    pub execution_provider: ExecutionProvider,
    /// Every model on every tile at full resolution, ignoring the reduced scales `models.toml`
    /// asks for (a ruler model's `max_side`, a crack model's coarse-to-fine gate): the
    /// reference path, slower (bench variant `full-resolution`).
    pub full_resolution: bool,
    /// Every quantized model replaced by the full-precision model it was made from (its
    /// `reference_file` in `models.toml`). On by default: on CPUs without VNNI or AMX (AVX2
    /// only) the INT8 crack model is no faster and a little less accurate; turn it off where
    /// INT8 pays (an Intel Xeon with AMX: 39 % less time a tile). Bench variants
    /// `full-precision` and `int8`.
    pub full_precision: bool,
}

impl DetectionConfig {
    /// How the models are loaded for `sessions` CPU workers.
    pub fn load_options(&self, sessions: usize) -> trestle_vision::runtime::LoadOptions {
        trestle_vision::runtime::LoadOptions {
            sessions,
            provider: self.execution_provider,
            full_precision: self.full_precision,
        }
    }
}

impl Default for DetectionConfig {
    fn default() -> Self {
        Self {
            tile: 0,
            overlap: 64,
            execution_provider: ExecutionProvider::Cpu,
            full_resolution: false,
            full_precision: trestle_vision::runtime::FULL_PRECISION_BY_DEFAULT,
        }
    }
}

/// Features, retrieval and defect matching.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MatchingConfig {
    /// Photos are shrunk to this long side before SIFT.
    pub max_side: u32,
    pub max_features: i32,
    /// SIFT's contrast threshold (OpenCV's default is 0.04): the lower 0.02 keeps the keypoints
    /// of dim, washed-out or low-texture photos. Applies to photos indexed after a change.
    pub contrast_threshold: f64,
    /// Lowe's ratio test.
    pub ratio: f32,
    /// FLANN's search effort: k-d tree leaves examined per descriptor (OpenCV's default is 32).
    pub flann_checks: i32,
    /// A photo pair needs this many geometric inliers to count as overlapping.
    pub min_inliers: usize,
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
    /// Retrieval in both directions: a photo is also matched with each earlier photo that
    /// would now rank it among its own candidates (of a zoomed pair, one photo may rank the
    /// other first while the other ranks it far down).
    pub retrieval_both_ways: bool,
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
    /// Geometric verification (MAGSAC homography / fundamental matrix) and mask agreement.
    /// Off is the paper's rule, kept for comparison: every ratio-test match votes.
    pub verify: bool,
    /// Keypoints within this many pixels of a ruler are dropped.
    pub utility_dilate_px: i64,
    /// Keypoint matches within this many pixels of a detection vote for it (thin cracks).
    pub vote_dilate_px: i64,
    /// A detection pair needs this many votes to be a defect match.
    pub min_votes: usize,
    /// Under a homography, this fraction of one mask must land on the other.
    pub min_agreement: f64,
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
    /// A photo that verified no pair at all is matched, once no photo waits for retrieval, with
    /// its best this many by S among every photo of the asset (retrieval ranked only those
    /// indexed before it, and nothing places it for the closure). 0 turns it off.
    pub isolated_top_k: usize,
}

impl MatchingConfig {
    /// How the photos' SIFT features are computed.
    pub fn features(&self) -> trestle_vision::features::Settings {
        trestle_vision::features::Settings {
            max_side: self.max_side,
            max_features: self.max_features,
            contrast: self.contrast_threshold,
        }
    }
}

impl Default for MatchingConfig {
    fn default() -> Self {
        Self {
            max_side: 2000,
            max_features: 6000,
            contrast_threshold: 0.02,
            ratio: 0.8,
            flann_checks: 32,
            guided: true,
            guided_radius_px: 50.0,
            retrieval_both_ways: true,
            rectify: true,
            retry_predicted: true,
            last_tries: true,
            min_inliers: 15,
            verify: true,
            transitive: true,
            max_pairs_per_photo: 12,
            max_pairs_per_hand_held_photo: 20,
            transitive_min_overlap: 0.15,
            transitive_common: 3,
            transitive_defects: true,
            skip_placed_apart: true,
            utility_dilate_px: 8,
            vote_dilate_px: 10,
            min_votes: 3,
            min_agreement: 0.5,
            vocabulary: PathBuf::from("models/vocabulary.bin"),
            top_k: 10,
            alpha: 0.5,
            min_score: 0.0,
            sequence_neighbours: 2,
            gps_radius_m: 0.0,
            gps_nearest: 0,
            zoom_top_k: 3,
            zoom_all_surveys: false,
            isolated_top_k: 30,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    /// Folder holding `models.toml` and the ONNX files it names.
    pub dir: PathBuf,
    /// The ONNX Runtime shared library (fetched by `scripts/bootstrap`).
    pub onnxruntime: PathBuf,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest request body accepted, in bytes (uploads of many photos included).
    pub max_request_bytes: u64,
    /// Largest single uploaded file, in bytes.
    pub max_file_bytes: u64,
    /// Largest detection import (COCO JSON), in bytes.
    pub max_import_bytes: u64,
    /// Largest image accepted, in pixels (width × height from the header, before decoding).
    pub max_pixels: u64,
    /// Most files in one upload request.
    pub max_files_per_request: usize,
    /// Deadline for every request but uploads.
    pub request_timeout_secs: u64,
    /// Deadline for an upload request, body included.
    pub upload_timeout_secs: u64,
    /// Most unfinished tasks before new work is refused with 503.
    pub max_pending_tasks: i64,
    /// Uploads are refused (507) unless the data dir's disk keeps this much free after them,
    /// so the database can always commit and the work that follows has room.
    pub min_free_disk_bytes: u64,
    /// Widest picture (overlay, chain or pair view) that may be asked for, pixels.
    pub max_render_width: u32,
    /// A picture not drawn within this is refused with 503 (ask again later).
    pub render_timeout_secs: u64,
    /// The cache of drawn pictures is kept under this size, bytes.
    pub render_cache_bytes: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct QueueConfig {
    /// Concurrent task workers (0: this process serves the API and leaves the work to others).
    pub workers: usize,
    /// Threads of the bounded pool that runs CPU work (decoding, vision).
    pub cpu_threads: usize,
    /// A claimed task's lease; the worker renews it every third of this.
    pub lease_secs: u64,
    pub max_attempts: i64,
    /// First retry delay; doubles with each attempt.
    pub backoff_base_ms: u64,
    /// On SIGTERM, running tasks get this long before they are requeued.
    pub shutdown_grace_secs: u64,
    /// Idle workers look for new work at least this often.
    pub poll_interval_ms: u64,
    /// Orphaned blobs and upload temp files older than this are swept.
    pub orphan_grace_secs: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct RateLimit {
    /// Sustained requests per second per API key (0 turns the limit off).
    pub per_second: f64,
    /// Requests a key may make in a burst.
    pub burst: u32,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            data_dir: PathBuf::from("data"),
            log_json: false,
            log_level: "info".into(),
            models: ModelsConfig::default(),
            limits: Limits::default(),
            queue: QueueConfig::default(),
            rate_limit: RateLimit::default(),
            matching: MatchingConfig::default(),
            detection: DetectionConfig::default(),
        }
    }
}

impl Default for ModelsConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("models"),
            onnxruntime: PathBuf::from(".deps/onnxruntime/libonnxruntime.so.1.31.1"),
        }
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_request_bytes: 4 << 30,
            max_file_bytes: 256 << 20,
            max_import_bytes: 256 << 20,
            max_pixels: 120_000_000,
            max_files_per_request: 200,
            request_timeout_secs: 30,
            upload_timeout_secs: 900,
            max_pending_tasks: 200_000,
            min_free_disk_bytes: 256 << 20,
            max_render_width: 4096,
            render_timeout_secs: 20,
            render_cache_bytes: 512 << 20,
        }
    }
}

impl Default for QueueConfig {
    fn default() -> Self {
        Self {
            workers: cores(),
            cpu_threads: cores(),
            lease_secs: 60,
            max_attempts: 5,
            backoff_base_ms: 2_000,
            shutdown_grace_secs: 20,
            poll_interval_ms: 500,
            orphan_grace_secs: 3_600,
        }
    }
}

impl Default for RateLimit {
    fn default() -> Self {
        Self {
            per_second: 50.0,
            burst: 500,
        }
    }
}

impl Config {
    /// Merges the layers; `overrides` holds only the flags given on the command line.
    pub fn load(
        file: Option<&Path>,
        overrides: serde_json::Value,
    ) -> Result<Self, Box<figment::Error>> {
        let mut figment = Figment::from(Serialized::defaults(Config::default()));
        if let Some(file) = file {
            if !file.exists() {
                return Err(Box::new(figment::Error::from(format!(
                    "config file {} does not exist",
                    file.display()
                ))));
            }
            figment = figment.merge(Toml::file(file));
        }
        figment
            .merge(Env::prefixed("TRESTLE_").split("__").ignore(&["config"]))
            .merge(Serialized::defaults(overrides))
            .extract()
            .map_err(Box::new)
    }

    pub fn db_path(&self) -> PathBuf {
        self.data_dir.join("trestle.db")
    }
}

#[cfg(test)]
#[allow(clippy::result_large_err)] // figment::Jail's closures return its own error type
mod tests {
    use super::*;

    #[test]
    fn layers_override_in_order() {
        figment::Jail::expect_with(|jail| {
            jail.create_file(
                "t.toml",
                "listen = \"0.0.0.0:1\"\ndata_dir = \"/from/file\"\n[limits]\nmax_pixels = 10\n",
            )?;
            jail.set_env("TRESTLE_DATA_DIR", "/from/env");
            jail.set_env("TRESTLE_LIMITS__MAX_FILE_BYTES", "77");
            let cfg = Config::load(
                Some(Path::new("t.toml")),
                serde_json::json!({"listen": "127.0.0.1:9"}),
            )
            .map_err(|e| *e)?;
            assert_eq!(cfg.listen, "127.0.0.1:9");
            assert_eq!(cfg.data_dir, PathBuf::from("/from/env"));
            assert_eq!(cfg.limits.max_pixels, 10);
            assert_eq!(cfg.limits.max_file_bytes, 77);
            assert_eq!(cfg.limits.max_files_per_request, 200);
            Ok(())
        });
    }

    #[test]
    fn unknown_keys_are_refused() {
        figment::Jail::expect_with(|jail| {
            jail.create_file("t.toml", "lisen = \"x\"\n")?;
            assert!(Config::load(Some(Path::new("t.toml")), serde_json::json!({})).is_err());
            Ok(())
        });
    }
}

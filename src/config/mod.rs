//! Layered configuration: defaults < TOML file < `TRESTLE_*` environment < command-line flags.

use std::path::{Path, PathBuf};

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{Deserialize, Serialize};
use trestle_core::machine::cores;
pub use trestle_vision::onnx::ExecutionProvider;

mod matching;
pub use matching::*;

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
    pub cors: CorsConfig,
    pub events: EventsConfig,
    pub store: StoreConfig,
    pub blobs: BlobsConfig,
    pub matching: MatchingConfig,
    pub detection: DetectionConfig,
}

/// Where the service's rows are kept.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct StoreConfig {
    /// `postgres://user:password@host:port/database` for a PostgreSQL database that many
    /// processes and machines share (its schema is made and kept up to date at start-up).
    /// Unset: the SQLite file `trestle.db` in the data directory.
    pub url: Option<String>,
}

/// Where photos and what is derived from them are kept.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct BlobsConfig {
    /// `s3://bucket/prefix?endpoint=http://host:port&region=us-east-1` for an S3-compatible
    /// bucket that many machines share (credentials from `AWS_ACCESS_KEY_ID` and
    /// `AWS_SECRET_ACCESS_KEY`), or `file://<folder>`. Unset: the data directory.
    pub url: Option<String>,
    /// With a bucket: the most bytes of photos this machine keeps as files for its decoders
    /// (trimmed to it at each orphan sweep).
    pub cache_bytes: u64,
}

impl Default for BlobsConfig {
    fn default() -> Self {
        Self {
            url: None,
            cache_bytes: 10 << 30,
        }
    }
}

/// The event log behind `GET /v1/events`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct EventsConfig {
    /// Events are kept this long: a client may resume a stream that broke off within it.
    pub keep_hours: u64,
    /// An open stream looks for new events this often.
    pub poll_ms: u64,
}

impl Default for EventsConfig {
    fn default() -> Self {
        Self {
            keep_hours: 72,
            poll_ms: 250,
        }
    }
}

/// Cross-origin requests from browser frontends served elsewhere.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct CorsConfig {
    /// Origins whose pages may call the API (`https://inspect.example.org`, scheme, host and
    /// port as the browser sends them), or `*` for any. None by default: no CORS headers.
    pub allowed_origins: Vec<String>,
    /// How long a browser may keep a preflight's answer.
    pub max_age_secs: u64,
}

impl Default for CorsConfig {
    fn default() -> Self {
        Self {
            allowed_origins: Vec::new(),
            max_age_secs: 600,
        }
    }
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
    /// A POST's `Idempotency-Key` and its answer are kept this long.
    pub idempotency_hours: u64,
    /// A resumable (tus) upload not completed within this is dropped with its bytes.
    pub upload_expiry_hours: u64,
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
            cors: CorsConfig::default(),
            events: EventsConfig::default(),
            store: StoreConfig::default(),
            blobs: BlobsConfig::default(),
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
            idempotency_hours: 24,
            upload_expiry_hours: 24,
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

    /// The configuration as it may be logged: a password in `store.url` replaced by `***`.
    pub fn redacted(&self) -> Config {
        let mut shown = self.clone();
        shown.store.url = shown.store.url.as_deref().map(redact_password);
        shown
    }
}

/// `scheme://user:password@host/...` with the password replaced by `***`.
fn redact_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    let authority_end = rest.find('/').unwrap_or(rest.len());
    match rest[..authority_end].rfind('@') {
        Some(at) => {
            let user = rest[..at].split(':').next().unwrap_or_default();
            format!("{scheme}://{user}:***{}", &rest[at..])
        }
        None => url.to_string(),
    }
}

#[cfg(test)]
#[allow(clippy::result_large_err)] // figment::Jail's closures return its own error type
mod tests {
    use super::*;

    #[test]
    fn a_store_password_is_not_logged() {
        let mut config = Config::default();
        config.store.url = Some("postgres://trestle:s3cret@db:5432/trestle".into());
        let shown = serde_json::to_string(&config.redacted()).unwrap();
        assert!(!shown.contains("s3cret"), "{shown}");
        assert!(
            shown.contains("postgres://trestle:***@db:5432/trestle"),
            "{shown}"
        );
        assert_eq!(
            redact_password("postgres://db/trestle"),
            "postgres://db/trestle"
        );
    }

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

    #[test]
    fn matching_is_set_by_stage_and_a_flat_key_is_refused_by_name() {
        figment::Jail::expect_with(|jail| {
            jail.create_file(
                "t.toml",
                "[matching.retrieval]\ntop_k = 7\n[matching.closure]\nguided = false\n",
            )?;
            jail.set_env("TRESTLE_MATCHING__VERIFY__MIN_INLIERS", "21");
            jail.set_env("TRESTLE_MATCHING__FEATURES__MAX_SIDE", "1500");
            let cfg =
                Config::load(Some(Path::new("t.toml")), serde_json::json!({})).map_err(|e| *e)?;
            assert_eq!(cfg.matching.retrieval.top_k, 7);
            assert!(!cfg.matching.closure.guided);
            assert_eq!(cfg.matching.verify.min_inliers, 21);
            assert_eq!(cfg.matching.features.max_side, 1500);
            assert_eq!(cfg.matching.features().max_side, 1500);
            assert!(cfg.matching.verify.geometric && cfg.matching.retrieval.both_ways);

            jail.create_file("old.toml", "[matching]\ntop_k = 7\n")?;
            let err = Config::load(Some(Path::new("old.toml")), serde_json::json!({}))
                .expect_err("a key of the flat [matching] table");
            assert!(err.to_string().contains("top_k"), "{err}");
            Ok(())
        });
    }
}

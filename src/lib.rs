//! Trestle: bridge and structure inspection as a long-running HTTP service.

pub mod api;
pub mod config;
pub mod defects;
pub mod error;
pub mod export;
pub mod failpoint;
pub mod healthcheck;
pub mod import;
pub mod jobs;
pub mod keys;
pub mod overlaps;
pub mod pictures;
pub mod render;
pub mod store;
pub mod upload;

use std::os::unix::fs::OpenOptionsExt;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use tokio::sync::Notify;

use crate::api::auth::RateLimiter;
use crate::api::AppState;
use crate::config::Config;
use crate::jobs::{App, CpuPool, Workers};

/// What a process of the service does: `trestle serve` answers the API (and runs tasks
/// unless `queue.workers` is 0); `trestle worker` runs tasks and answers only its health and
/// metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Api,
    Worker,
}

/// A started service: state for the router, and the workers behind it.
pub struct Service {
    pub state: AppState,
    pub workers: Workers,
    /// Set on the first start only: the admin key, shown once.
    pub new_admin_key: Option<String>,
}

impl Service {
    /// Opens the store, recovers what a crash left behind, loads the models and starts the workers.
    pub async fn start(config: Config) -> anyhow::Result<Self> {
        Self::start_as(config, Role::Api).await
    }

    /// `start`, for a process of `role`.
    pub async fn start_as(config: Config, role: Role) -> anyhow::Result<Self> {
        if role == Role::Worker && config.queue.workers == 0 {
            anyhow::bail!("a worker process with queue.workers = 0 would run nothing");
        }
        api::cors_layer(&config.cors).map_err(|e| anyhow::anyhow!(e))?;
        let config = Arc::new(config);
        std::fs::create_dir_all(&config.data_dir)?;
        let db = store::Db::connect(config.store.url.as_deref(), &config.db_path()).await?;
        let blobs = store::blobs::open(
            config.blobs.url.as_deref(),
            &config.data_dir,
            config.blobs.cache_bytes,
        )
        .await?;
        let runtime_dir = config.models.dir.clone();
        let library = config.models.onnxruntime.clone();
        let options = config.detection.load_options(config.queue.cpu_threads);
        let runtime = tokio::task::spawn_blocking(move || {
            trestle_vision::runtime::load(&runtime_dir, &library, options)
        })
        .await?;
        let app = App {
            db: db.clone(),
            blobs,
            cpu: CpuPool::new(config.queue.cpu_threads),
            config: config.clone(),
            wake: Arc::new(Notify::new()),
            descriptor: runtime.descriptor.clone(),
            segmenters: runtime.segmenters.clone(),
        };

        // Other processes may share the queue: only the tasks nobody can still be running go
        // back to it (expired leases, and this machine's processes that are gone).
        let requeued = jobs::owner::recover_at_start(&db).await?;
        if requeued > 0 {
            tracing::warn!(
                tasks = requeued,
                "requeued tasks left processing by a process that is gone"
            );
        }
        // The API process on its own folder and its own SQLite file sweeps every file no row
        // names (an interrupted upload's or deletion's); on a bucket other machines share, on
        // a database other API processes share, or in a worker beside an API, a photo not
        // yet committed may be another process's: only past the grace.
        let alone =
            role == Role::Api && !app.blobs.shared() && app.db.engine() == store::Engine::Sqlite;
        let grace = if alone {
            Duration::ZERO
        } else {
            Duration::from_secs(config.queue.orphan_grace_secs)
        };
        jobs::sweep_orphans(&app, grace).await?;

        let new_admin_key = match role {
            Role::Api => ensure_admin_key(&app).await?,
            Role::Worker => None,
        };
        match &runtime.onnxruntime {
            Ok(info) => {
                tracing::info!(onnxruntime = %info, models = runtime.models.len(), "models loaded")
            }
            Err(e) => {
                tracing::warn!(error = %e, "ONNX Runtime not loaded: /readyz reports not ready")
            }
        }
        for model in runtime.models.iter().filter(|m| !m.loaded) {
            tracing::warn!(model = %model.name, error = ?model.error, "model not loaded");
        }

        let handlers = jobs::handlers();
        let task_kinds = Arc::new(handlers.iter().map(|h| h.kind().as_str()).collect());
        let workers = jobs::start_workers(app.clone(), handlers);
        let state = AppState {
            limiter: Arc::new(RateLimiter::new(
                config.rate_limit.per_second,
                config.rate_limit.burst,
            )),
            app,
            runtime: Arc::new(runtime),
            metrics: api::metrics_handle(),
            task_kinds,
            shutting_down: Arc::new(AtomicBool::new(false)),
            requests: CpuPool::new(trestle_core::machine::cores().div_ceil(2)),
            upload_writers: Default::default(),
        };
        Ok(Self {
            state,
            workers,
            new_admin_key,
        })
    }

    pub fn router(&self) -> Router {
        api::router(self.state.clone())
    }

    /// A worker process's: `/healthz`, `/readyz` and `/metrics` only.
    pub fn worker_router(&self) -> Router {
        api::worker_router(self.state.clone())
    }
}

/// On the first start, creates an admin key (scope `*`) and writes it to `<data-dir>/admin.key` (mode 0600).
async fn ensure_admin_key(app: &App) -> anyhow::Result<Option<String>> {
    let mut tx = app.db.write().await?;
    let Some(secret) = keys::first_admin(&mut tx).await? else {
        return Ok(None);
    };
    let path = app.config.data_dir.join("admin.key");
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&path)?;
    std::io::Write::write_all(&mut file, format!("{secret}\n").as_bytes())?;
    file.sync_all()?;
    tx.commit().await?;
    Ok(Some(secret))
}

/// Logs to stderr at `log_level` (or RUST_LOG), as JSON lines with `log_json`.
pub fn init_logging(config: &Config) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&config.log_level));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if config.log_json {
        builder
            .json()
            .flatten_event(true)
            .with_current_span(true)
            .init();
    } else {
        builder.init();
    }
}

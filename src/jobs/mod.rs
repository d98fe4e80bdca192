//! The durable task queue: a worker pool that claims tasks with a lease, renews it while the
//! handler runs, retries with backoff, and gives work back on shutdown. Task handlers here are
//! the only glue between stored rows and computation: one file per task kind.

pub mod chains;
pub mod close_graph;
pub mod deliver;
pub mod detect;
pub mod index;
pub mod ingest;
pub mod match_pairs;
pub mod match_photo;
pub mod owner;
pub mod pairing;
pub mod purge;
pub mod retrieval;
mod worker;

use std::sync::Arc;

use async_trait::async_trait;
use tokio::sync::{Notify, Semaphore};

use crate::config::Config;
use crate::store::blobs::{Blob, BlobStore, LocalFile};
use crate::store::tasks::{self, NewTask, Task};
use crate::store::{Db, StoreError, Tx};

pub use worker::{start_workers, sweep_orphans, Workers};

pub use trestle_core::TaskKind;

/// Detection classes whose keypoints are dropped before retrieval and matching.
pub const MASKED_OUT: &[&str] = &["ruler", "gauge"];
/// Detection classes that are not defects: they never join chains.
pub use trestle_core::NOT_DEFECTS;

/// Detection rows as masks for voting, dilated by `dilate_px`; undecodable ones are skipped.
pub fn regions(
    dets: &[crate::store::detections::Detection],
    dilate_px: i64,
) -> Vec<trestle_vision::votes::Region> {
    dets.iter()
        .filter_map(|d| {
            let mask = trestle_core::coco::Mask::from_rle(
                [d.mask_height as u32, d.mask_width as u32],
                &d.rle,
            )
            .ok()?;
            trestle_vision::votes::Region::new(d.id, d.class.clone(), mask, dilate_px)
        })
        .collect()
}

/// Whether (x, y) lies in one of the dilated `regions`: the keypoints the index and the
/// matching leave out under rulers.
pub fn covered(regions: &[trestle_vision::votes::Region], x: f32, y: f32) -> bool {
    regions
        .iter()
        .any(|r| r.dilated.contains(f64::from(x), f64::from(y)))
}

/// After an asset's matches changed: its chains are joined again and what is still to match
/// is planned again (each queued once).
pub async fn after_matches(tx: &mut Tx, app: &App, asset_id: i64) -> Result<(), StoreError> {
    for kind in [TaskKind::Chains, TaskKind::CloseGraph] {
        let mut next = app.new_task(kind);
        next.asset_id = Some(asset_id);
        tasks::enqueue_once(tx, &next).await?;
    }
    Ok(())
}

/// Why an attempt failed, which decides what happens next.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    /// The task's input is bad: retrying cannot help, so it fails alone at once.
    #[error("{0}")]
    Input(String),
    /// Something outside the input went wrong: retried with backoff.
    #[error("{0}")]
    Transient(String),
    /// Another worker owns the task now, or it was canceled: the result was rolled back.
    #[error("the task's lease was lost or it was canceled")]
    LeaseLost,
}

impl From<StoreError> for TaskError {
    fn from(e: StoreError) -> Self {
        TaskError::Transient(e.to_string())
    }
}

/// A stored file that cannot be read: missing, the task fails at once (no retry brings it
/// back); anything else is retried.
pub fn stored_file_error(e: std::io::Error) -> TaskError {
    if e.kind() == std::io::ErrorKind::NotFound {
        TaskError::Input("the stored file is missing".into())
    } else {
        TaskError::Transient(format!("reading the stored file: {e}"))
    }
}

/// Work for the CPU runs here: `spawn_blocking` bounded by a semaphore, so the async runtime
/// stays responsive and the cores are not oversubscribed.
#[derive(Clone)]
pub struct CpuPool {
    permits: Arc<Semaphore>,
}

impl CpuPool {
    pub fn new(threads: usize) -> Self {
        Self {
            permits: Arc::new(Semaphore::new(threads.max(1))),
        }
    }

    pub async fn run<F, R>(&self, f: F) -> Result<R, tokio::task::JoinError>
    where
        F: FnOnce() -> R + Send + 'static,
        R: Send + 'static,
    {
        let permit = self
            .permits
            .clone()
            .acquire_owned()
            .await
            .expect("cpu pool is never closed");
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            if let Err(e) = crate::failpoint::hit(crate::failpoint::CPU_JOB) {
                // A job has no error channel of its own: an injected error fails it as a panic does.
                panic!("{e}");
            }
            f()
        })
        .await
    }
}

/// The application: the repository, the blob store, the configuration, the CPU pool and the
/// loaded models, shared by the API's handlers and the task handlers (one clone each).
#[derive(Clone)]
pub struct App {
    pub db: Db,
    pub blobs: Arc<dyn BlobStore>,
    pub config: Arc<Config>,
    pub cpu: CpuPool,
    pub wake: Arc<Notify>,
    /// The CNN descriptor of retrieval, if models.toml lists one.
    pub descriptor: Option<Arc<trestle_vision::descriptor::Descriptor>>,
    /// The detection models, if models.toml lists any.
    pub segmenters: Vec<Arc<trestle_vision::detect::Segmenter>>,
}

impl App {
    /// Tells idle workers that new work was committed.
    pub fn wake_workers(&self) {
        self.wake.notify_waiters();
    }

    /// A task of `kind` at its kind's priority.
    pub fn new_task(&self, kind: TaskKind) -> NewTask {
        NewTask {
            kind: kind.as_str(),
            priority: kind.priority(),
            max_attempts: self.config.queue.max_attempts,
            ..NewTask::default()
        }
    }

    /// The photo as a file on this machine. A photo missing from the store fails its task at
    /// once (no retry brings it back); any other error is retried.
    pub async fn photo_file(&self, sha256: &str) -> Result<LocalFile, TaskError> {
        self.blobs
            .local_file(Blob::Photo(sha256))
            .await
            .map_err(stored_file_error)
    }

    /// Refuses new work when the backlog is at its bound.
    pub async fn has_room(&self) -> Result<bool, StoreError> {
        Ok(tasks::unfinished(&self.db, None).await? < self.config.limits.max_pending_tasks)
    }
}

/// One running attempt: the handler's view of the queue.
pub struct TaskContext {
    pub app: App,
    pub owner: String,
}

impl TaskContext {
    pub async fn begin(&self) -> Result<Tx, TaskError> {
        Ok(self.app.db.write().await?)
    }

    /// Marks the task succeeded in the same transaction as its result, then commits both.
    pub async fn succeed(&self, mut tx: Tx, task: &Task) -> Result<(), TaskError> {
        if !tasks::succeed(&mut tx, task.id, &self.owner).await? {
            tx.rollback().await?;
            return Err(TaskError::LeaseLost);
        }
        crate::failpoint::hit(crate::failpoint::TASK_BEFORE_COMMIT)
            .map_err(|e| TaskError::Transient(e.to_string()))?;
        tx.commit().await?;
        Ok(())
    }
}

#[async_trait]
pub trait TaskHandler: Send + Sync + 'static {
    fn kind(&self) -> TaskKind;
    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError>;
}

/// The handlers this build registers.
pub fn handlers() -> Vec<Arc<dyn TaskHandler>> {
    vec![
        Arc::new(ingest::Ingest),
        Arc::new(detect::Detect),
        Arc::new(index::Index),
        Arc::new(match_photo::Match),
        Arc::new(match_pairs::MatchPairs),
        Arc::new(chains::Chains),
        Arc::new(close_graph::CloseGraph),
        Arc::new(purge::Purge),
        Arc::new(deliver::Deliver),
    ]
}

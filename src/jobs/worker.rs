//! Worker loops: claim, run with a heartbeat, record the outcome; stop cleanly on shutdown.

use std::collections::HashMap;
use std::future::Future;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::future::{Fuse, FusedFuture};
use futures_util::FutureExt;
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;

use super::{App, TaskContext, TaskError, TaskHandler};
use crate::failpoint;
use crate::store::tasks::{self, Lease, Task};
use crate::store::{images, StoreError};

/// The running worker pool and the background maintenance loops.
pub struct Workers {
    stop_claiming: CancellationToken,
    abort_running: CancellationToken,
    set: JoinSet<()>,
    grace: Duration,
}

impl Workers {
    /// Stops taking work, lets running tasks finish within the grace period, requeues the rest.
    pub async fn shutdown(mut self) {
        self.stop_claiming.cancel();
        let drained = tokio::time::timeout(self.grace, async {
            while self.set.join_next().await.is_some() {}
        })
        .await;
        if drained.is_err() {
            tracing::warn!("grace period over: requeueing the tasks still running");
            self.abort_running.cancel();
            while self.set.join_next().await.is_some() {}
        }
    }
}

enum Outcome<R = Result<(), TaskError>> {
    Finished(R),
    Canceled,
    LeaseLost,
    Shutdown,
}

pub fn start_workers(app: App, handlers: Vec<Arc<dyn TaskHandler>>) -> Workers {
    let stop_claiming = CancellationToken::new();
    let abort_running = CancellationToken::new();
    let handlers: Arc<HashMap<&'static str, Arc<dyn TaskHandler>>> = Arc::new(
        handlers
            .into_iter()
            .map(|h| (h.kind().as_str(), h))
            .collect(),
    );
    let mut set = JoinSet::new();
    let owner = super::owner::process_owner();
    for n in 0..app.config.queue.workers {
        let ctx = TaskContext {
            app: app.clone(),
            owner: format!("{owner}-{n}"),
        };
        set.spawn(worker_loop(
            ctx,
            handlers.clone(),
            stop_claiming.clone(),
            abort_running.clone(),
        ));
    }
    set.spawn(maintenance_loop(app.clone(), stop_claiming.clone()));
    // A process that runs tasks also queues the webhooks' deliveries.
    if app.config.queue.workers > 0 {
        set.spawn(super::deliver::fan_out_loop(
            app.clone(),
            stop_claiming.clone(),
        ));
    }
    Workers {
        stop_claiming,
        abort_running,
        set,
        grace: Duration::from_secs(app.config.queue.shutdown_grace_secs),
    }
}

async fn worker_loop(
    ctx: TaskContext,
    handlers: Arc<HashMap<&'static str, Arc<dyn TaskHandler>>>,
    stop: CancellationToken,
    abort: CancellationToken,
) {
    let kinds: Vec<&str> = handlers.keys().copied().collect();
    let cfg = &ctx.app.config.queue;
    let lease_ms = (cfg.lease_secs * 1000) as i64;
    let poll = Duration::from_millis(cfg.poll_interval_ms);
    while !stop.is_cancelled() {
        let wake = ctx.app.wake.notified();
        match tasks::claim(&ctx.app.db, &ctx.owner, lease_ms, &kinds).await {
            Ok(Some(task)) => {
                let handler = handlers[task.kind.as_str()].clone();
                run_one(&ctx, handler.as_ref(), task, &abort).await;
            }
            Ok(None) => {
                tokio::select! {
                    _ = wake => {}
                    _ = tokio::time::sleep(poll) => {}
                    _ = stop.cancelled() => {}
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "claiming a task failed");
                tokio::time::sleep(poll).await;
            }
        }
    }
}

async fn run_one(
    ctx: &TaskContext,
    handler: &dyn TaskHandler,
    task: Task,
    abort: &CancellationToken,
) {
    let cfg = &ctx.app.config.queue;
    let lease_ms = (cfg.lease_secs * 1000) as i64;
    let span =
        tracing::info_span!("task", task_id = task.id, kind = %task.kind, attempt = task.attempts);
    let started = Instant::now();
    let outcome = {
        // A panicking handler fails its attempt (retried like any transient error) instead of
        // taking the worker loop down with it.
        let work = async {
            AssertUnwindSafe(async {
                failpoint::hit(failpoint::TASK_RUN)
                    .map_err(|e| TaskError::Transient(e.to_string()))?;
                handler.run(ctx, &task).await
            })
            .catch_unwind()
            .await
            .unwrap_or_else(|panic| {
                Err(TaskError::Transient(format!(
                    "the handler panicked: {}",
                    panic_message(panic.as_ref())
                )))
            })
        };
        let beat = || tasks::heartbeat(&ctx.app.db, task.id, &ctx.owner, lease_ms);
        let period = Duration::from_millis((lease_ms / 3).max(50) as u64);
        with_heartbeat(work, period, beat, abort, &span).await
    };
    let elapsed = started.elapsed().as_secs_f64();
    let label = match &outcome {
        Outcome::Finished(Ok(())) => "succeeded",
        Outcome::Finished(Err(TaskError::Input(_))) => "failed",
        Outcome::Finished(Err(TaskError::Transient(_))) => "retried",
        Outcome::Finished(Err(TaskError::LeaseLost)) | Outcome::LeaseLost => "lease_lost",
        Outcome::Canceled => "canceled",
        Outcome::Shutdown => "requeued",
    };
    metrics::histogram!("trestle_task_duration_seconds", "kind" => task.kind.clone(), "outcome" => label)
        .record(elapsed);
    let result = match outcome {
        Outcome::Finished(Ok(())) => {
            tracing::info!(parent: &span, seconds = elapsed, "task succeeded");
            Ok(())
        }
        Outcome::Finished(Err(TaskError::Input(msg))) => {
            record_failure(ctx, &task, &msg, None).await
        }
        Outcome::Finished(Err(TaskError::Transient(msg))) => {
            let exp = (task.attempts - 1).clamp(0, 16) as u32;
            let delay = (cfg.backoff_base_ms.saturating_mul(1 << exp)).min(600_000) as i64;
            record_failure(ctx, &task, &msg, Some(delay)).await
        }
        Outcome::Finished(Err(TaskError::LeaseLost)) | Outcome::LeaseLost => {
            tracing::warn!(parent: &span, "lease lost: result discarded");
            Ok(())
        }
        Outcome::Canceled => tasks::finish_canceled(&ctx.app.db, task.id, &ctx.owner).await,
        Outcome::Shutdown => tasks::requeue(&ctx.app.db, task.id, &ctx.owner).await,
    };
    if let Err(e) = result {
        // The lease runs out and recovery requeues the task.
        tracing::error!(parent: &span, error = %e, "recording the task's outcome failed");
    }
}

/// Runs `work` to its end while `beat` renews its lease every `period`, side by side: a beat
/// that waits for the database (behind the work's own write transaction, as SQLite makes it)
/// never pauses the work. Awaited in turn, each such beat stopped the work while it held the
/// write lock, so the beat waited out the busy timeout, failed, and the next one did the same:
/// a task with many writes in one transaction held the lock for minutes and every other writer
/// failed with "database is locked" (the crash test's stuck close_graph). One beat is in flight
/// at a time; the work ends early when a beat finds the lease lost or a cancel asked for, or on
/// `abort`.
async fn with_heartbeat<W, B, F>(
    work: W,
    period: Duration,
    mut beat: B,
    abort: &CancellationToken,
    span: &tracing::Span,
) -> Outcome<W::Output>
where
    W: Future,
    B: FnMut() -> F,
    F: Future<Output = Result<Lease, StoreError>>,
{
    tokio::pin!(work);
    let in_flight = Fuse::terminated();
    tokio::pin!(in_flight);
    let mut ticks = tokio::time::interval(period);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    ticks.tick().await;
    loop {
        tokio::select! {
            result = &mut work => return Outcome::Finished(result),
            lease = &mut in_flight, if !in_flight.is_terminated() => match lease {
                Ok(Lease::Held) => {}
                Ok(Lease::CancelRequested) => return Outcome::Canceled,
                Ok(Lease::Lost) => return Outcome::LeaseLost,
                Err(e) => tracing::warn!(parent: span, error = %e, "heartbeat failed"),
            },
            _ = ticks.tick(), if in_flight.is_terminated() => in_flight.set(beat().fuse()),
            _ = abort.cancelled() => return Outcome::Shutdown,
        }
    }
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> &str {
    panic
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| panic.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("(no message)")
}

async fn record_failure(
    ctx: &TaskContext,
    task: &Task,
    error: &str,
    retry_in_ms: Option<i64>,
) -> Result<(), StoreError> {
    let mut tx = ctx.app.db.write().await?;
    let status = tasks::fail_attempt(&mut tx, task, &ctx.owner, error, retry_in_ms).await?;
    if status == Some(tasks::FAILED) {
        if let Some(image_id) = task.image_id {
            images::set_failed(&mut tx, image_id, &format!("{}: {error}", task.kind)).await?;
        }
        tracing::warn!(task_id = task.id, kind = %task.kind, error, "task failed");
    } else {
        tracing::info!(task_id = task.id, kind = %task.kind, error, "task will be retried");
    }
    tx.commit().await
}

/// Requeues tasks whose lease ran out, sweeps orphaned blobs and forgets expired idempotency
/// keys and events, until shutdown.
async fn maintenance_loop(app: App, stop: CancellationToken) {
    let cfg = &app.config.queue;
    let mut reap = tokio::time::interval(Duration::from_secs((cfg.lease_secs / 2).max(1)));
    let mut sweep = tokio::time::interval(Duration::from_secs(cfg.orphan_grace_secs.clamp(1, 600)));
    let grace = Duration::from_secs(cfg.orphan_grace_secs);
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = reap.tick() => match tasks::recover(&app.db, None).await {
                Ok(0) => {}
                Ok(n) => { tracing::warn!(tasks = n, "requeued tasks whose lease ran out"); app.wake_workers(); }
                Err(e) => tracing::warn!(error = %e, "lease recovery failed"),
            },
            _ = sweep.tick() => {
                if let Err(e) = sweep_orphans(&app, grace).await {
                    tracing::warn!(error = %e, "orphan sweep failed");
                }
                let kept = crate::store::hours_ms(app.config.limits.idempotency_hours);
                if let Err(e) = crate::store::idempotency::sweep(&app.db, crate::store::now_ms().saturating_sub(kept)).await {
                    tracing::warn!(error = %e, "forgetting old idempotency keys failed");
                }
                if let Err(e) = sweep_uploads(&app).await {
                    tracing::warn!(error = %e, "dropping expired uploads failed");
                }
                let kept = crate::store::hours_ms(app.config.events.keep_hours);
                if let Err(e) = crate::store::events::sweep(&app.db, crate::store::now_ms().saturating_sub(kept)).await {
                    tracing::warn!(error = %e, "forgetting old events failed");
                }
            }
        }
    }
}

/// Drops the resumable uploads that expired, with their bytes, and the bytes of uploads no
/// longer known (a deleted survey's).
async fn sweep_uploads(app: &App) -> Result<(), crate::store::StoreError> {
    use crate::store::uploads;
    for id in uploads::expire(&app.db, crate::store::now_ms()).await? {
        app.blobs
            .remove(crate::store::blobs::Blob::Upload(&id))
            .await?;
    }
    app.blobs
        .sweep_uploads(&uploads::all_ids(&app.db).await?)
        .await?;
    Ok(())
}

pub async fn sweep_orphans(
    app: &App,
    grace: Duration,
) -> Result<crate::store::blobs::SweepReport, crate::store::StoreError> {
    let _gc = app.blobs.gc_guard().await;
    let referenced = images::all_hashes(&app.db).await?;
    let report = app.blobs.sweep(&referenced, grace).await?;
    app.blobs
        .sweep_features(&images::all_ids(&app.db).await?)
        .await?;
    if report.orphan_blobs + report.temp_files > 0 {
        tracing::info!(
            orphan_blobs = report.orphan_blobs,
            temp_files = report.temp_files,
            "swept orphaned files"
        );
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use std::cell::Cell;

    use super::*;

    /// Work of 20 steps of 10 ms, with beats every 50 ms that each wait 1 s for the database.
    /// Returns the outcome, when the work ended (virtual time) and how many beats started.
    async fn run_with_slow_beats() -> (Outcome<u32>, Duration, u32) {
        let start = tokio::time::Instant::now();
        let started = Cell::new(0);
        let work = async {
            for _ in 0..20 {
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
            7
        };
        let beat = || {
            started.set(started.get() + 1);
            async move {
                tokio::time::sleep(Duration::from_secs(1)).await;
                Ok(Lease::Held)
            }
        };
        let outcome = with_heartbeat(
            work,
            Duration::from_millis(50),
            beat,
            &CancellationToken::new(),
            &tracing::Span::none(),
        )
        .await;
        (outcome, start.elapsed(), started.get())
    }

    #[tokio::test(start_paused = true)]
    async fn a_slow_heartbeat_never_pauses_the_work() {
        let (outcome, took, beats) = run_with_slow_beats().await;
        assert!(matches!(outcome, Outcome::Finished(7)));
        // 200 ms of work; awaited in turn, the first beat alone would have held it for 1 s.
        assert!(took < Duration::from_millis(300), "{took:?}");
        assert_eq!(beats, 1, "one beat in flight at a time");
    }

    #[tokio::test(start_paused = true)]
    async fn a_beat_that_finds_the_lease_lost_or_a_cancel_stops_the_work() {
        let slow = || async {
            tokio::time::sleep(Duration::from_secs(60)).await;
        };
        for (lease, lost) in [(Lease::Lost, true), (Lease::CancelRequested, false)] {
            let outcome = with_heartbeat(
                slow(),
                Duration::from_millis(50),
                || async move { Ok(lease) },
                &CancellationToken::new(),
                &tracing::Span::none(),
            )
            .await;
            match outcome {
                Outcome::LeaseLost => assert!(lost),
                Outcome::Canceled => assert!(!lost),
                _ => panic!("the work ran on after the beat said {lease:?}"),
            }
        }
    }
}

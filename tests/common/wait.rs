//! Waits that judge progress, with limits scaled to the machine's speed.

use std::time::{Duration, Instant};

use serde_json::Value;

use super::*;

/// How many times slower this machine runs now than the one the tests' time limits were set
/// on (a quiet 2-core Intel Xeon), never below 1: a fixed CPU workload timed
/// once per test binary, the median of three. A machine that is slower, or shares its cores
/// with other tests or a CPU hog, gets limits that much longer.
pub fn speed_factor() -> f64 {
    const WORKLOAD_STEPS: u64 = 20_000_000;
    static FACTOR: std::sync::OnceLock<f64> = std::sync::OnceLock::new();
    *FACTOR.get_or_init(|| {
        // An integer loop in this (unoptimised) test crate, like the service's own code in a
        // debug build; REFERENCE_SECS is its median on a quiet 2-core Intel Xeon of the
        // project's kind.
        const REFERENCE_SECS: f64 = 0.075;
        let mut times: Vec<f64> = (0..3)
            .map(|_| {
                let started = Instant::now();
                let mut x = std::hint::black_box(0x9e37_79b9_7f4a_7c15u64);
                let mut sum = 0u64;
                for _ in 0..WORKLOAD_STEPS {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    sum = sum.wrapping_add(x);
                }
                std::hint::black_box(sum);
                started.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let factor = (times[1] / REFERENCE_SECS).max(1.0);
        eprintln!(
            "speed factor of this machine now: {factor:.2} ({:.3} s for the workload)",
            times[1]
        );
        factor
    })
}

/// `limit` scaled by [`speed_factor`].
pub fn scaled(limit: Duration) -> Duration {
    limit.mul_f64(speed_factor())
}

/// One look at a server's queue, read from its database (WAL: readers never block it).
struct QueueLook {
    /// Unfinished tasks: enqueued or processing.
    pending: Vec<trestle::store::tasks::Task>,
    /// Tasks that ended (succeeded, failed or canceled), over the whole table.
    finished: i64,
    now_ms: i64,
}

async fn look_at_queue(pool: &trestle::store::Db) -> QueueLook {
    let pending = sqlx::query_as(
        "SELECT * FROM tasks WHERE status IN ('enqueued', 'processing') ORDER BY id",
    )
    .fetch_all(pool)
    .await
    .unwrap();
    let finished = sqlx::query_scalar(
        "SELECT COUNT(*) FROM tasks WHERE status IN ('succeeded', 'failed', 'canceled')",
    )
    .fetch_one(pool)
    .await
    .unwrap();
    QueueLook {
        pending,
        finished,
        now_ms: chrono::Utc::now().timestamp_millis(),
    }
}

/// What a stuck wait prints: every unfinished task with its lease, then the server's log.
fn queue_report(remote: &Remote, look: &QueueLook) -> String {
    queue_summary(look, remote.lease) + &remote.log_tail()
}

/// Every unfinished task (the first 40) with its attempts, lease and last heartbeat.
fn queue_summary(look: &QueueLook, lease: Duration) -> String {
    let lease_ms = lease.as_millis() as i64;
    let ago = |t: i64| format!("{:+.1} s", (t - look.now_ms) as f64 / 1000.0);
    let mut out = format!(
        "{} unfinished tasks, {} finished (times relative to now; lease {} s):\n",
        look.pending.len(),
        look.finished,
        lease_ms / 1000
    );
    for t in look.pending.iter().take(40) {
        out += &format!(
            "  task {} {} {} attempts {}/{} run_after {} lease_owner {} lease_until {} last heartbeat {} started {} error {:?}\n",
            t.id,
            t.kind,
            t.status,
            t.attempts,
            t.max_attempts,
            ago(t.run_after),
            t.lease_owner.as_deref().unwrap_or("-"),
            t.lease_until.map_or("-".into(), ago),
            t.lease_until.map_or("-".into(), |u| ago(u - lease_ms)),
            t.started_at.map_or("-".into(), ago),
            t.error,
        );
    }
    out
}

/// What counts as movement: the finished count, and each unfinished task with its lease (a claim
/// sets it, a heartbeat moves it).
type QueueState = (i64, Vec<(i64, Option<i64>)>);

/// Since when a due task has waited while nothing ran, and since when nothing moved.
#[derive(Default)]
struct Watch {
    seen: Option<QueueState>,
    progress_at: Option<Instant>,
    idle_since: Option<Instant>,
    finished: i64,
    finished_at: Option<Instant>,
    /// Whether a minute without a finished task was reported (the old guard failed there).
    told_slow: bool,
}

impl Watch {
    /// Takes in one look; why the queue is stuck, if it is.
    fn judge(&mut self, look: &QueueLook, lease: Duration) -> Option<String> {
        let now = Instant::now();
        let state = (
            look.finished,
            look.pending.iter().map(|t| (t.id, t.lease_until)).collect(),
        );
        if self.seen.as_ref() != Some(&state) {
            self.seen = Some(state);
            self.progress_at = Some(now);
        }
        if self.finished_at.is_none() || look.finished != self.finished {
            self.finished = look.finished;
            self.finished_at = Some(now);
            self.told_slow = false;
        }
        // Where the old guard (no task finished for a minute) failed: said, not failed, so
        // that a log shows whether the work was slow (tasks running and heartbeating) or stuck.
        if !self.told_slow && now - self.finished_at.unwrap_or(now) > Duration::from_secs(60) {
            self.told_slow = true;
            eprintln!("no task finished for a minute (slow, not stuck, while they heartbeat):");
            eprintln!("{}", queue_summary(look, lease));
        }
        let lease = scaled(lease);
        let processing: Vec<_> = look
            .pending
            .iter()
            .filter(|t| t.status == "processing")
            .collect();
        // A running task heartbeats every third of its lease; one whose lease ran out a whole
        // lease ago was neither renewed nor reaped.
        let lease_ms = lease.as_millis() as i64;
        if let Some(t) = processing
            .iter()
            .find(|t| t.lease_until.is_some_and(|u| u + lease_ms < look.now_ms))
        {
            return Some(format!(
                "task {} ({}) kept its expired lease for over a lease period: no heartbeat, no reaper",
                t.id, t.kind
            ));
        }
        // Idle workers claim due work within their poll interval; due work that nobody claims
        // for a whole lease period while nothing runs is a stall (a lost wake-up, or a task
        // that recovery left unclaimable).
        let due = look
            .pending
            .iter()
            .find(|t| t.status == "enqueued" && t.run_after <= look.now_ms);
        match due {
            Some(t) if processing.is_empty() => {
                let since = *self.idle_since.get_or_insert(now);
                if now - since > lease {
                    return Some(format!(
                        "task {} ({}) has been due for {:?} and nothing runs",
                        t.id,
                        t.kind,
                        now - since
                    ));
                }
            }
            _ => self.idle_since = None,
        }
        // The backstop: no task finished, was claimed or heartbeat for this long.
        let still = now - self.progress_at.unwrap_or(now);
        (still > scaled(Duration::from_secs(180))).then(|| {
            format!("no progress for {still:?}: no task finished, was claimed or heartbeat")
        })
    }
}

/// Waits until no task is left, judging progress rather than wall time: a task finishing, a
/// task claimed or a running task's heartbeat is progress (a long run leaves minutes of queued
/// work, and the overlap-graph closure adds work as it goes: neither is a hang). It fails on a
/// stall ([`stuck`]), with every unfinished task and the end of the server's log.
pub async fn wait_all_finished(remote: &Remote) -> Value {
    let pool = trestle::store::Db::connect(
        remote.store_url.as_deref(),
        &remote.data_dir.join("trestle.db"),
    )
    .await
    .unwrap();
    let mut watch = Watch::default();
    loop {
        let look = look_at_queue(&pool).await;
        if look.pending.is_empty() {
            pool.close().await;
            return remote.get_json("/v1/tasks?limit=1000").await;
        }
        if let Some(why) = watch.judge(&look, remote.lease) {
            panic!("the queue is stuck: {why}\n{}", queue_report(remote, &look));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

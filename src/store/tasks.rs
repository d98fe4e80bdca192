//! The durable task queue's rows: enqueue, claim with a lease, heartbeat, finish, recover.
//! All task-claim logic lives here, so moving to another engine touches one file.

use sqlx::FromRow;

use super::{now_ms, Db, Flag, Page, StoreError, Tx};

pub const ENQUEUED: &str = "enqueued";
pub const PROCESSING: &str = "processing";
pub const SUCCEEDED: &str = "succeeded";
pub const FAILED: &str = "failed";
pub const CANCELED: &str = "canceled";
pub const STATUSES: &[&str] = &[ENQUEUED, PROCESSING, SUCCEEDED, FAILED, CANCELED];

#[derive(Debug, Clone, FromRow)]
pub struct Task {
    pub id: i64,
    pub kind: String,
    pub status: String,
    pub priority: i64,
    pub asset_id: Option<i64>,
    pub survey_id: Option<i64>,
    pub image_id: Option<i64>,
    pub payload: String,
    pub attempts: i64,
    pub max_attempts: i64,
    pub run_after: i64,
    pub lease_owner: Option<String>,
    pub lease_until: Option<i64>,
    #[sqlx(try_from = "Flag")]
    pub cancel_requested: bool,
    pub error: Option<String>,
    pub enqueued_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
}

#[derive(Debug, Clone, Default)]
pub struct NewTask {
    pub kind: &'static str,
    pub priority: i64,
    pub asset_id: Option<i64>,
    pub survey_id: Option<i64>,
    pub image_id: Option<i64>,
    pub payload: serde_json::Value,
    pub max_attempts: i64,
}

pub async fn enqueue(tx: &mut Tx, new: &NewTask) -> Result<Task, StoreError> {
    let now = now_ms();
    let payload = if new.payload.is_null() {
        "{}".to_string()
    } else {
        new.payload.to_string()
    };
    sqlx::query_as(
        "INSERT INTO tasks (kind, status, priority, asset_id, survey_id, image_id, payload, max_attempts, run_after, enqueued_at)
         VALUES (?, 'enqueued', ?, ?, ?, ?, ?, ?, ?, ?) RETURNING *",
    )
    .bind(new.kind)
    .bind(new.priority)
    .bind(new.asset_id)
    .bind(new.survey_id)
    .bind(new.image_id)
    .bind(payload)
    .bind(new.max_attempts.max(1))
    .bind(now)
    .bind(now)
    .fetch_one(&mut *tx)
    .await.map_err(StoreError::from)
}

/// Enqueues unless the same kind is already waiting for the same asset and image: a second
/// `chains` of an asset, or a second `match` of a photo, would only repeat the first.
pub async fn enqueue_once(tx: &mut Tx, new: &NewTask) -> Result<Option<Task>, StoreError> {
    let Flag(waiting) = sqlx::query_scalar(
        "SELECT EXISTS (SELECT 1 FROM tasks WHERE kind = ? AND asset_id IS NOT DISTINCT FROM ?
                          AND image_id IS NOT DISTINCT FROM ? AND status = 'enqueued')",
    )
    .bind(new.kind)
    .bind(new.asset_id)
    .bind(new.image_id)
    .fetch_one(&mut *tx)
    .await?;
    if waiting {
        return Ok(None);
    }
    enqueue(tx, new).await.map(Some)
}

/// Kinds that run one at a time per asset.
pub const SERIAL_PER_ASSET: &[&str] = &["chains", "close_graph"];

/// Claims the most urgent due task of the given kinds, in one atomic statement. A kind in
/// [`SERIAL_PER_ASSET`] is not claimed while another of its kind runs for the same asset.
pub async fn claim(
    pool: &Db,
    owner: &str,
    lease_ms: i64,
    kinds: &[&str],
) -> Result<Option<Task>, StoreError> {
    let now = now_ms();
    let kinds = serde_json::to_string(kinds).unwrap_or_else(|_| "[]".into());
    // A write of its own: claims take turns on every engine (the rule for SERIAL_PER_ASSET
    // reads the other claims), and a status change writes an event.
    let mut tx = pool.write().await?;
    let claimed = sqlx::query_as(
        "UPDATE tasks SET status = 'processing', lease_owner = ?1, lease_until = ?2,
                attempts = attempts + 1, started_at = ?3, error = NULL
         WHERE id = (SELECT id FROM tasks
                     WHERE status = 'enqueued' AND run_after <= ?3
                       AND kind IN (SELECT value FROM json_each(?4))
                       AND NOT (kind IN (SELECT value FROM json_each(?5)) AND EXISTS (
                           SELECT 1 FROM tasks p WHERE p.status = 'processing' AND p.kind = tasks.kind AND p.asset_id = tasks.asset_id))
                     ORDER BY priority DESC, run_after, id LIMIT 1)
           AND status = 'enqueued'
         RETURNING *",
    )
    .bind(owner)
    .bind(now + lease_ms)
    .bind(now)
    .bind(kinds)
    .bind(serde_json::to_string(SERIAL_PER_ASSET).unwrap_or_else(|_| "[]".into()))
    .fetch_optional(&mut tx)
    .await?;
    tx.commit().await?;
    Ok(claimed)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lease {
    Held,
    CancelRequested,
    Lost,
}

/// Renews the lease; tells the worker whether it still holds the task and whether to stop.
pub async fn heartbeat(
    pool: &Db,
    id: i64,
    owner: &str,
    lease_ms: i64,
) -> Result<Lease, StoreError> {
    let row: Option<Flag> = sqlx::query_scalar(
        "UPDATE tasks SET lease_until = ? WHERE id = ? AND status = 'processing' AND lease_owner = ?
         RETURNING cancel_requested",
    )
    .bind(now_ms() + lease_ms)
    .bind(id)
    .bind(owner)
    .fetch_optional(pool)
    .await?;
    Ok(match row {
        None => Lease::Lost,
        Some(Flag(true)) => Lease::CancelRequested,
        Some(Flag(false)) => Lease::Held,
    })
}

/// Marks the task succeeded inside the handler's own result transaction.
/// Returns false (and the caller must roll back) when the lease was lost or the task canceled.
pub async fn succeed(tx: &mut Tx, id: i64, owner: &str) -> Result<bool, StoreError> {
    let done = sqlx::query(
        "UPDATE tasks SET status = 'succeeded', finished_at = ?, lease_owner = NULL, lease_until = NULL
         WHERE id = ? AND status = 'processing' AND lease_owner = ? AND cancel_requested = 0",
    )
    .bind(now_ms())
    .bind(id)
    .bind(owner)
    .execute(&mut *tx)
    .await?;
    Ok(done.rows_affected() > 0)
}

/// Ends an attempt that failed: retried after `retry_in_ms`, or failed for good when
/// `retry_in_ms` is None or the attempts are spent. Returns the new status, None if the lease was lost.
pub async fn fail_attempt(
    tx: &mut Tx,
    task: &Task,
    owner: &str,
    error: &str,
    retry_in_ms: Option<i64>,
) -> Result<Option<&'static str>, StoreError> {
    let now = now_ms();
    let retry = retry_in_ms.filter(|_| task.attempts < task.max_attempts);
    let status = if retry.is_some() { ENQUEUED } else { FAILED };
    let done = sqlx::query(
        "UPDATE tasks SET status = ?, error = ?, run_after = ?, lease_owner = NULL, lease_until = NULL,
                finished_at = CASE WHEN ? = 'failed' THEN ? ELSE NULL END
         WHERE id = ? AND status = 'processing' AND lease_owner = ?",
    )
    .bind(status)
    .bind(error)
    .bind(now + retry.unwrap_or(0))
    .bind(status)
    .bind(now)
    .bind(task.id)
    .bind(owner)
    .execute(&mut *tx)
    .await?;
    Ok((done.rows_affected() > 0).then_some(status))
}

/// Ends a task whose cancellation was requested while it ran.
pub async fn finish_canceled(pool: &Db, id: i64, owner: &str) -> Result<(), StoreError> {
    let mut tx = pool.write().await?;
    sqlx::query(
        "UPDATE tasks SET status = 'canceled', finished_at = ?, lease_owner = NULL, lease_until = NULL
         WHERE id = ? AND status = 'processing' AND lease_owner = ?",
    )
    .bind(now_ms())
    .bind(id)
    .bind(owner)
    .execute(&mut tx)
    .await?;
    tx.commit().await?;
    Ok(())
}

/// Gives a task back to the queue without counting the attempt (shutdown).
pub async fn requeue(pool: &Db, id: i64, owner: &str) -> Result<(), StoreError> {
    let mut tx = pool.write().await?;
    sqlx::query(
        "UPDATE tasks SET status = 'enqueued', attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END, lease_owner = NULL,
                lease_until = NULL, started_at = NULL
         WHERE id = ? AND status = 'processing' AND lease_owner = ?",
    )
    .bind(id)
    .bind(owner)
    .execute(&mut tx)
    .await?;
    tx.commit().await?;
    Ok(())
}

/// Returns to the queue every `processing` task whose lease ran out, or, given an owner whose
/// process is gone, every task it held (a canceled one is finished as canceled).
pub async fn recover(pool: &Db, gone_owner: Option<&str>) -> Result<u64, StoreError> {
    let mut tx = pool.write().await?;
    let done = sqlx::query(
        "UPDATE tasks SET status = CASE WHEN cancel_requested <> 0 THEN 'canceled' ELSE 'enqueued' END,
                finished_at = CASE WHEN cancel_requested <> 0 THEN ?1 ELSE NULL END,
                lease_owner = NULL, lease_until = NULL
         WHERE status = 'processing' AND (lease_owner = ?2 OR (?2 IS NULL AND lease_until < ?1))",
    )
    .bind(now_ms())
    .bind(gone_owner)
    .execute(&mut tx)
    .await?;
    tx.commit().await?;
    Ok(done.rows_affected())
}

/// Who holds the tasks that are processing now (their lease owners).
pub async fn processing_owners(pool: &Db) -> Result<Vec<String>, StoreError> {
    Ok(sqlx::query_scalar(
        "SELECT DISTINCT lease_owner FROM tasks WHERE status = 'processing' AND lease_owner IS NOT NULL",
    )
    .fetch_all(pool)
    .await?)
}

pub async fn get(db: impl super::Conn<'_>, id: i64) -> Result<Option<Task>, StoreError> {
    sqlx::query_as("SELECT * FROM tasks WHERE id = ?")
        .bind(id)
        .fetch_optional(db)
        .await
        .map_err(StoreError::from)
}

#[derive(Debug, Clone, Default)]
pub struct TaskFilter {
    pub status: Option<String>,
    pub kind: Option<String>,
    pub asset_id: Option<i64>,
    pub image_id: Option<i64>,
}

pub async fn list(
    pool: &Db,
    filter: &TaskFilter,
    allowed_assets: Option<&[i64]>,
    page: Page,
) -> Result<(Vec<Task>, i64), StoreError> {
    let scope = super::assets::scope_json(allowed_assets);
    const WHERE: &str = "WHERE (?1 IS NULL OR status = ?1) AND (?2 IS NULL OR kind = ?2)
          AND (?3 IS NULL OR asset_id = ?3) AND (?4 IS NULL OR image_id = ?4)
          AND (?5 IS NULL OR asset_id IN (SELECT CAST(value AS BIGINT) FROM json_each(?5)))";
    let total = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM tasks {WHERE}"))
        .bind(&filter.status)
        .bind(&filter.kind)
        .bind(filter.asset_id)
        .bind(filter.image_id)
        .bind(&scope)
        .fetch_one(pool)
        .await?;
    let rows = sqlx::query_as(&format!(
        "SELECT * FROM tasks {WHERE} AND (?8 IS NULL OR id < ?8) ORDER BY id DESC LIMIT ?6 OFFSET ?7"
    ))
    .bind(&filter.status)
    .bind(&filter.kind)
    .bind(filter.asset_id)
    .bind(filter.image_id)
    .bind(&scope)
    .bind(page.limit)
    .bind(page.offset)
    // Newest first: the page after task `after` holds older ones.
    .bind(page.after)
    .fetch_all(pool)
    .await?;
    Ok((rows, total))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CancelOutcome {
    /// It had not started: it is canceled now.
    Canceled,
    /// It is running: the worker stops it at its next heartbeat.
    Requested,
    /// It had already finished.
    Finished,
}

pub async fn cancel(tx: &mut Tx, id: i64) -> Result<Option<CancelOutcome>, StoreError> {
    let Some(status): Option<String> = sqlx::query_scalar("SELECT status FROM tasks WHERE id = ?")
        .bind(id)
        .fetch_optional(&mut *tx)
        .await?
    else {
        return Ok(None);
    };
    let outcome = match status.as_str() {
        ENQUEUED => {
            sqlx::query("UPDATE tasks SET status = 'canceled', finished_at = ? WHERE id = ?")
                .bind(now_ms())
                .bind(id)
                .execute(&mut *tx)
                .await?;
            CancelOutcome::Canceled
        }
        PROCESSING => {
            sqlx::query("UPDATE tasks SET cancel_requested = 1 WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            CancelOutcome::Requested
        }
        _ => CancelOutcome::Finished,
    };
    Ok(Some(outcome))
}

/// Which unfinished tasks a deletion makes pointless.
#[derive(Debug, Clone, Copy)]
pub enum Owner {
    Asset(i64),
    Survey(i64),
    Image(i64),
}

/// Cancels the unfinished tasks of a deleted asset, survey or image.
pub async fn cancel_owned(tx: &mut Tx, owner: Owner) -> Result<(), StoreError> {
    let (column, id) = match owner {
        Owner::Asset(id) => ("asset_id", id),
        Owner::Survey(id) => ("survey_id", id),
        Owner::Image(id) => ("image_id", id),
    };
    sqlx::query(&format!(
        "UPDATE tasks SET status = 'canceled', finished_at = ? WHERE {column} = ? AND status = 'enqueued' AND kind != 'purge'"
    ))
    .bind(now_ms())
    .bind(id)
    .execute(&mut *tx)
    .await?;
    sqlx::query(&format!(
        "UPDATE tasks SET cancel_requested = 1 WHERE {column} = ? AND status = 'processing' AND kind != 'purge'"
    ))
    .bind(id)
    .execute(&mut *tx)
    .await?;
    Ok(())
}

pub async fn unfinished(
    db: impl super::Conn<'_>,
    asset_id: Option<i64>,
) -> Result<i64, StoreError> {
    sqlx::query_scalar(
        "SELECT COUNT(*) FROM tasks WHERE status IN ('enqueued', 'processing') AND (?1 IS NULL OR asset_id = ?1)",
    )
    .bind(asset_id)
    .fetch_one(db)
    .await.map_err(StoreError::from)
}

/// The asset's unfinished tasks of any kind not in `except`.
pub async fn unfinished_besides(
    db: impl super::Conn<'_>,
    asset_id: i64,
    except: &[&str],
) -> Result<i64, StoreError> {
    let except = serde_json::to_string(except).unwrap_or_else(|_| "[]".into());
    sqlx::query_scalar(
        "SELECT COUNT(*) FROM tasks WHERE status IN ('enqueued', 'processing') AND asset_id = ?
           AND kind NOT IN (SELECT value FROM json_each(?))",
    )
    .bind(asset_id)
    .bind(except)
    .fetch_one(db)
    .await
    .map_err(StoreError::from)
}

/// The pairs (photo, other) that the asset's unfinished tasks of `kind` were given to match
/// (payload `{"pairs": [other, ...]}` of a photo's task): asked for, not matched yet.
pub async fn queued_pairs(
    db: impl super::Conn<'_>,
    asset_id: i64,
    kind: &str,
) -> Result<Vec<(i64, i64)>, StoreError> {
    let rows: Vec<(i64, String)> = sqlx::query_as(
        "SELECT image_id, payload FROM tasks
         WHERE status IN ('enqueued', 'processing') AND asset_id = ? AND kind = ? AND image_id IS NOT NULL",
    )
    .bind(asset_id)
    .bind(kind)
    .fetch_all(db)
    .await?;
    Ok(rows
        .into_iter()
        .flat_map(|(image_id, payload)| {
            let payload: serde_json::Value = serde_json::from_str(&payload).unwrap_or_default();
            let others: Vec<i64> = payload["pairs"]
                .as_array()
                .map(|pairs| pairs.iter().filter_map(serde_json::Value::as_i64).collect())
                .unwrap_or_default();
            others.into_iter().map(move |other| (image_id, other))
        })
        .collect())
}

/// Unfinished tasks by kind and status, for the queue-depth gauge.
pub async fn depth(pool: &Db) -> Result<Vec<(String, String, i64)>, StoreError> {
    sqlx::query_as(
        "SELECT kind, status, COUNT(*) FROM tasks WHERE status IN ('enqueued', 'processing') GROUP BY kind, status",
    )
    .fetch_all(pool)
    .await.map_err(StoreError::from)
}

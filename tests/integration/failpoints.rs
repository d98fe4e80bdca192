//! The failure points compiled into test builds (`src/failpoint.rs`), one test each, against
//! the real binary: it crashes, panics or fails at exactly that moment, and what follows is
//! checked. Nothing acknowledged is lost, nothing half-done stays, and the work finishes.

use crate::common;

use std::path::Path;
use std::time::Duration;

use common::*;
use serde_json::Value;
use trestle::failpoint::EXIT_CODE;

const QUICK: &[(&str, &str)] = &[
    ("TRESTLE_QUEUE__POLL_INTERVAL_MS", "50"),
    ("TRESTLE_QUEUE__BACKOFF_BASE_MS", "100"),
    ("TRESTLE_MATCHING__FEATURES__MAX_FEATURES", "400"),
];

fn with(failpoints: &str) -> Vec<(&str, &str)> {
    let mut env = QUICK.to_vec();
    env.push(("FAILPOINTS", failpoints));
    env
}

async fn scalar(db: &Path, sql: &str) -> i64 {
    let db = open_store(db.parent().unwrap()).await;
    let n = sqlx::query_scalar(sql)
        .fetch_one(db.sqlite())
        .await
        .unwrap();
    db.close().await;
    n
}

async fn integrity(db: &Path) -> String {
    let db = open_store(db.parent().unwrap()).await;
    let ok = db.integrity_check().await.unwrap();
    db.close().await;
    ok
}

fn tasks_of(list: &Value, kind: &str) -> Vec<Value> {
    list["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["kind"] == kind)
        .cloned()
        .collect()
}

#[test]
fn a_crash_after_the_blob_rename_acknowledges_nothing_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("trestle.db");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut server = Server::start(dir.path(), &with("blob.after_rename=exit"));
    let survey = rt.block_on(server.new_survey());
    let photo = jpeg(640, 480, 1);
    let answer = rt.block_on(server.upload(survey, &[("a.jpg", &photo)]));
    assert!(
        answer.is_err(),
        "the upload was answered although the server crashed before its commit: {answer:?}"
    );
    assert_eq!(server.wait_exit(Duration::from_secs(10)), Some(EXIT_CODE));
    // The crash came after the rename: the blob is in place, its row is not.
    let blobs = dir.path().join("blobs/sha256");
    assert_eq!(
        files_under(&blobs).len(),
        1,
        "the blob was renamed into place"
    );
    assert_eq!(rt.block_on(scalar(&db, "SELECT COUNT(*) FROM images")), 0);

    // On a database other API processes may share (PostgreSQL), the start-up sweep spares
    // files younger than the grace, which another process may be about to commit: no grace
    // here, so it sweeps at once there too.
    let mut restart = QUICK.to_vec();
    if postgres_wanted() {
        restart.push(("TRESTLE_QUEUE__ORPHAN_GRACE_SECS", "0"));
    }
    let server = Server::start(dir.path(), &restart);
    assert!(
        files_under(&blobs).is_empty(),
        "start-up swept the orphan blob"
    );
    assert_eq!(rt.block_on(integrity(&db)), "ok");
    // The client retries, and this time it is stored and processed.
    let r = rt
        .block_on(server.upload(survey, &[("a.jpg", &photo)]))
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    rt.block_on(wait_all_finished(&server));
    let image = rt.block_on(server.get_json(&format!("/v1/surveys/{survey}/images")));
    assert_eq!(image["total"], 1, "{image}");
    assert_eq!(image["items"][0]["sha256"], sha256_hex(&photo));
    assert_eq!(files_under(&blobs).len(), 1);
}

#[test]
fn a_crash_before_a_task_commits_reruns_it_once() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("trestle.db");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut server = Server::start(dir.path(), &with("task.before_commit=1*exit"));
    let survey = rt.block_on(server.new_survey());
    let photo = jpeg(640, 480, 2);
    let r = rt
        .block_on(server.upload(survey, &[("a.jpg", &photo)]))
        .unwrap();
    assert_eq!(
        r.status().as_u16(),
        201,
        "the upload commits before any task"
    );
    assert_eq!(server.wait_exit(Duration::from_secs(30)), Some(EXIT_CODE));
    // The ingest task wrote its result and crashed before the commit: none of it is stored.
    assert_eq!(
        rt.block_on(scalar(
            &db,
            "SELECT COUNT(*) FROM tasks WHERE kind = 'ingest' AND status = 'processing'"
        )),
        1
    );
    assert_eq!(
        rt.block_on(scalar(
            &db,
            "SELECT COUNT(*) FROM tasks WHERE kind != 'ingest'"
        )),
        0,
        "nothing the ingest task enqueued was committed"
    );

    let server = Server::start(dir.path(), QUICK);
    let tasks = rt.block_on(wait_all_finished(&server));
    let ingest = tasks_of(&tasks, "ingest");
    assert_eq!(ingest.len(), 1);
    assert_eq!(ingest[0]["status"], "succeeded");
    assert_eq!(
        ingest[0]["attempts"], 2,
        "the crashed attempt counts: {ingest:?}"
    );
    for kind in ["detect", "index", "match"] {
        let of_kind = tasks_of(&tasks, kind);
        assert_eq!(of_kind.len(), 1, "{kind} enqueued exactly once: {tasks}");
        assert_eq!(of_kind[0]["status"], "succeeded");
    }
    let progress = rt.block_on(server.get_json("/v1/assets/1/progress"));
    assert_eq!(progress["ingested"], 1, "{progress}");
    assert_eq!(progress["indexed"], 1, "{progress}");
    assert_eq!(rt.block_on(integrity(&db)), "ok");
}

#[test]
fn a_panic_inside_a_task_is_retried_and_the_worker_lives_on() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    // One worker: if the panic took it down, nothing would ever finish.
    let mut env = with("task.run=1*panic");
    env.push(("TRESTLE_QUEUE__WORKERS", "1"));
    let mut server = Server::start(dir.path(), &env);
    let survey = rt.block_on(server.new_survey());
    let photos: Vec<Vec<u8>> = (0..2).map(|i| jpeg(640, 480, 10 + i)).collect();
    let files: Vec<(&str, &[u8])> = photos.iter().map(|p| ("p.jpg", p.as_slice())).collect();
    let r = rt.block_on(server.upload(survey, &files)).unwrap();
    assert_eq!(r.status().as_u16(), 201);
    let tasks = rt.block_on(wait_all_finished(&server));
    let items = tasks["items"].as_array().unwrap();
    assert!(items.iter().all(|t| t["status"] == "succeeded"), "{tasks}");
    let retried: Vec<_> = items.iter().filter(|t| t["attempts"] == 2).collect();
    assert_eq!(
        retried.len(),
        1,
        "exactly the panicked task ran again, and succeeded: {tasks}"
    );
    assert_eq!(
        server.wait_exit(Duration::ZERO),
        None,
        "the server still runs"
    );
    server.kill9();
}

#[test]
fn a_panic_in_a_cpu_job_fails_only_that_request() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("trestle.db");
    let rt = tokio::runtime::Runtime::new().unwrap();
    // The first CPU job is the upload's own decode check.
    let server = Server::start(dir.path(), &with("cpu.job=1*panic"));
    let survey = rt.block_on(server.new_survey());
    let photo = jpeg(640, 480, 3);
    let r = rt
        .block_on(server.upload(survey, &[("a.jpg", &photo)]))
        .unwrap();
    assert_eq!(r.status().as_u16(), 500);
    let body: Value = rt.block_on(r.json()).unwrap();
    assert_eq!(body["error"]["code"], "internal", "{body}");
    assert_eq!(rt.block_on(scalar(&db, "SELECT COUNT(*) FROM images")), 0);
    assert!(files_under(&dir.path().join("blobs/sha256")).is_empty());
    assert!(files_under(&dir.path().join("blobs/tmp")).is_empty());

    let r = rt
        .block_on(server.upload(survey, &[("a.jpg", &photo)]))
        .unwrap();
    assert_eq!(r.status().as_u16(), 201, "the pool still works");
    let tasks = rt.block_on(wait_all_finished(&server));
    assert!(
        tasks["items"]
            .as_array()
            .unwrap()
            .iter()
            .all(|t| t["status"] == "succeeded" && t["attempts"] == 1),
        "{tasks}"
    );
}

#[test]
fn a_crash_during_an_index_save_is_redone_on_restart() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("trestle.db");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut server = Server::start(dir.path(), &with("index.after_features=1*exit"));
    let survey = rt.block_on(server.new_survey());
    let photo = jpeg(640, 480, 4);
    let r = rt
        .block_on(server.upload(survey, &[("a.jpg", &photo)]))
        .unwrap();
    assert_eq!(r.status().as_u16(), 201);
    assert_eq!(server.wait_exit(Duration::from_secs(60)), Some(EXIT_CODE));
    // The features file is written, the index rows are not.
    assert!(
        dir.path().join("features/1.feat").exists(),
        "the crash came after the features file was written"
    );
    assert_eq!(
        rt.block_on(scalar(&db, "SELECT COUNT(*) FROM image_index")),
        0
    );

    let server = Server::start(dir.path(), QUICK);
    let tasks = rt.block_on(wait_all_finished(&server));
    let index = tasks_of(&tasks, "index");
    assert_eq!(index.len(), 1, "{tasks}");
    assert_eq!(index[0]["status"], "succeeded");
    assert_eq!(index[0]["attempts"], 2);
    assert_eq!(tasks_of(&tasks, "match").len(), 1, "matched once: {tasks}");
    assert_eq!(
        rt.block_on(scalar(&db, "SELECT COUNT(*) FROM image_index")),
        1
    );
    let progress = rt.block_on(server.get_json("/v1/assets/1/progress"));
    assert_eq!(progress["indexed"], 1, "{progress}");
    assert_eq!(rt.block_on(integrity(&db)), "ok");
}

/// A close_graph task that plans for longer than SQLite's busy timeout (10 s) holds no write lock
/// meanwhile: an upload is answered at once, and the task's own heartbeat and the others' claims
/// go through. Planning under the write lock made every writer wait and, past the busy timeout,
/// fail with "database is locked" (issue 24: the crash test's stalls and its refused import).
#[test]
fn a_slow_closure_plan_blocks_no_writer() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("trestle.db");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let sim = tempfile::tempdir().unwrap();
    simulate_uav(sim.path(), 4, 3);
    let server = Server::start(dir.path(), &with("close_graph.planning=1*sleep12000"));
    rt.block_on(import_survey(&server, sim.path()));
    let planning =
        "SELECT COUNT(*) FROM tasks WHERE kind = 'close_graph' AND status = 'processing'";
    let started = std::time::Instant::now();
    while rt.block_on(scalar(&db, planning)) == 0 {
        assert!(
            started.elapsed() < scaled(Duration::from_secs(120)),
            "no close_graph task started"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The close_graph task is asleep in its plan now (its first hit sleeps 12 s).
    let survey = rt.block_on(server.new_survey());
    let photo = jpeg(640, 480, 77);
    let asked = std::time::Instant::now();
    let answer = rt
        .block_on(server.upload(survey, &[("tablet.jpg", &photo)]))
        .unwrap();
    let waited = asked.elapsed();
    assert_eq!(answer.status().as_u16(), 201, "{}", server.log_tail());
    assert!(
        waited < Duration::from_secs(6),
        "the upload waited {waited:?} behind the close_graph task's plan"
    );
    assert!(
        rt.block_on(scalar(&db, planning)) == 1,
        "the plan was still running when the upload was answered"
    );
    let tasks = rt.block_on(wait_all_finished(&server));
    assert!(
        tasks["items"]
            .as_array()
            .unwrap()
            .iter()
            .all(|t| t["status"] == "succeeded"),
        "{tasks}"
    );
    assert!(
        !server.log_tail().contains("database is locked"),
        "{}",
        server.log_tail()
    );
}

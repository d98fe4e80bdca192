//! Crash safety with the real binary: uploads while tasks run, `kill -9` at random moments,
//! restart; then every acknowledged upload is there with the right bytes, no task is left
//! `processing`, all tasks finish, the database is sound and no orphan file remains.
//! Also: SIGTERM drains gracefully.

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use rand::Rng;
use serde_json::{json, Value};

const ENV: &[(&str, &str)] = &[
    ("TRESTLE_QUEUE__LEASE_SECS", "2"),
    ("TRESTLE_QUEUE__POLL_INTERVAL_MS", "50"),
];

async fn setup(server: &Server) -> i64 {
    let http = client();
    let asset: Value = http
        .post(server.url("/v1/assets"))
        .bearer_auth(&server.key)
        .json(&json!({"name": "crash bridge"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let survey: Value = http
        .post(server.url(&format!("/v1/assets/{}/surveys", asset["id"])))
        .bearer_auth(&server.key)
        .json(&json!({"name": "s", "captured_on": "2026-01-01", "source": "uav"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    survey["id"].as_i64().unwrap()
}

/// Keeps uploading batches until the server dies; returns what was acknowledged: image id -> sha256.
async fn upload_until_killed(
    base: String,
    key: String,
    survey: i64,
    seed: u32,
) -> HashMap<i64, String> {
    let http = client();
    let mut acked = HashMap::new();
    for batch in 0u32.. {
        let photos: Vec<Vec<u8>> = (0..3)
            .map(|i| jpeg(800, 600, seed * 10_000 + batch * 10 + i))
            .collect();
        let names: Vec<String> = (0..3).map(|i| format!("p{seed}_{batch}_{i}.jpg")).collect();
        let files: Vec<(&str, &[u8])> = names
            .iter()
            .zip(&photos)
            .map(|(n, p)| (n.as_str(), p.as_slice()))
            .collect();
        let (boundary, body) = multipart(&files);
        let sent = http
            .post(format!("{base}/v1/surveys/{survey}/images"))
            .bearer_auth(&key)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await;
        let Ok(response) = sent else { break };
        if !response.status().is_success() {
            break;
        }
        let Ok(body) = response.json::<Value>().await else {
            break;
        };
        for f in body["files"].as_array().unwrap() {
            acked.insert(
                f["image_id"].as_i64().unwrap(),
                f["image"]["sha256"].as_str().unwrap().to_string(),
            );
        }
    }
    acked
}

async fn wait_all_finished(server: &Server) -> Value {
    let http = client();
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let mut pending = 0;
        for status in ["enqueued", "processing"] {
            let r: Value = http
                .get(server.url(&format!("/v1/tasks?status={status}&limit=1")))
                .bearer_auth(&server.key)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
            pending += r["total"].as_i64().unwrap();
        }
        if pending == 0 {
            return http
                .get(server.url("/v1/tasks?limit=1000"))
                .bearer_auth(&server.key)
                .send()
                .await
                .unwrap()
                .json()
                .await
                .unwrap();
        }
        assert!(Instant::now() < deadline, "tasks never finished");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn files_under(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.file_type().unwrap().is_dir() {
                stack.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out
}

#[test]
fn kill_nine_while_uploading_loses_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut rng = rand::thread_rng();
    let mut acked: HashMap<i64, String> = HashMap::new();
    let mut survey = None;
    let cycles = 6;
    let mut interrupted = 0;
    for cycle in 0..cycles {
        if cycle > 0 {
            // Started without workers, so what it shows is what start-up recovery left:
            // no task stays `processing` after the crash.
            let mut probe = Server::start(dir.path(), &[("TRESTLE_QUEUE__WORKERS", "0")]);
            let processing: Value = rt.block_on(async {
                client()
                    .get(probe.url("/v1/tasks?status=processing"))
                    .bearer_auth(&probe.key)
                    .send()
                    .await
                    .unwrap()
                    .json()
                    .await
                    .unwrap()
            });
            assert_eq!(
                processing["total"], 0,
                "cycle {cycle}: a task was left processing after restart"
            );
            probe.kill9();
        }
        let mut server = Server::start(dir.path(), ENV);
        let s = *survey.get_or_insert_with(|| rt.block_on(setup(&server)));
        let uploaders: Vec<_> = (0..4)
            .map(|u| {
                rt.spawn(upload_until_killed(
                    server.base.clone(),
                    server.key.clone(),
                    s,
                    cycle * 10 + u,
                ))
            })
            .collect();
        std::thread::sleep(Duration::from_millis(rng.gen_range(1000..3000)));
        server.kill9();
        for u in uploaders {
            acked.extend(rt.block_on(u).unwrap());
        }
        interrupted += rt.block_on(async {
            let pool = trestle::store::open(&dir.path().join("trestle.db"))
                .await
                .unwrap();
            let n: i64 =
                sqlx::query_scalar("SELECT COUNT(*) FROM tasks WHERE status = 'processing'")
                    .fetch_one(&pool)
                    .await
                    .unwrap();
            pool.close().await;
            n
        });
    }
    eprintln!(
        "{} uploads acknowledged, {interrupted} tasks killed mid-run over {cycles} crashes",
        acked.len()
    );
    assert!(
        interrupted > 0,
        "no crash hit a running task: the test proved nothing about recovery"
    );
    assert!(
        acked.len() >= 10,
        "the test acknowledged too few uploads ({}) to mean anything",
        acked.len()
    );

    let server = Server::start(dir.path(), ENV);
    let tasks = rt.block_on(wait_all_finished(&server));
    let http = client();
    rt.block_on(async {
        for (id, sha) in &acked {
            let r = http
                .get(server.url(&format!("/v1/images/{id}/file")))
                .bearer_auth(&server.key)
                .send()
                .await
                .unwrap();
            assert_eq!(
                r.status().as_u16(),
                200,
                "acknowledged image {id} is missing"
            );
            assert_eq!(
                &sha256_hex(&r.bytes().await.unwrap()),
                sha,
                "image {id} has the wrong bytes"
            );
        }
        let progress: Value = http
            .get(server.url("/v1/assets/1/progress"))
            .bearer_auth(&server.key)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(progress["ingested"], progress["images_total"], "{progress}");
        assert_eq!(progress["failed"], 0);
    });
    for t in tasks["items"].as_array().unwrap() {
        assert_eq!(t["status"], "succeeded", "{t}");
    }
    drop(server);

    // The database is sound, and every file on disk belongs to a row.
    let (integrity, hashes) = rt.block_on(async {
        let pool = trestle::store::open(&dir.path().join("trestle.db"))
            .await
            .unwrap();
        let integrity = trestle::store::integrity_check(&pool).await.unwrap();
        let hashes = trestle::store::images::all_hashes(&pool).await.unwrap();
        (integrity, hashes)
    });
    assert_eq!(integrity, "ok");
    let blobs = files_under(&dir.path().join("blobs/sha256"));
    for blob in &blobs {
        let name = blob.file_name().unwrap().to_string_lossy().to_string();
        assert!(hashes.contains(&name), "orphan blob {name} was not swept");
    }
    assert_eq!(blobs.len(), hashes.len(), "every image's blob is on disk");
    assert!(
        files_under(&dir.path().join("blobs/tmp")).is_empty(),
        "temp files were swept"
    );
}

#[test]
fn sigterm_drains_then_restart_finishes_the_work() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut server = Server::start(
        dir.path(),
        &[
            ("TRESTLE_QUEUE__SHUTDOWN_GRACE_SECS", "5"),
            ("TRESTLE_QUEUE__WORKERS", "1"),
        ],
    );
    let survey = rt.block_on(setup(&server));
    let photos: Vec<Vec<u8>> = (0..12).map(|i| jpeg(1600, 1200, 500 + i)).collect();
    let files: Vec<(&str, &[u8])> = photos.iter().map(|p| ("p.jpg", p.as_slice())).collect();
    let (boundary, body) = multipart(&files);
    let status = rt.block_on(async {
        client()
            .post(server.url(&format!("/v1/surveys/{survey}/images")))
            .bearer_auth(&server.key)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
            .unwrap()
            .status()
    });
    assert_eq!(status.as_u16(), 201);
    let started = Instant::now();
    let exit = server.terminate();
    assert!(exit.success(), "SIGTERM exits cleanly: {exit:?}");
    assert!(
        started.elapsed() < Duration::from_secs(15),
        "shutdown took {:?}",
        started.elapsed()
    );

    let server = Server::start(dir.path(), &[]);
    let tasks = rt.block_on(wait_all_finished(&server));
    let items = tasks["items"].as_array().unwrap();
    assert_eq!(items.len(), 12);
    assert!(
        items
            .iter()
            .all(|t| t["status"] == "succeeded" && t["attempts"] == 1),
        "a drained task is not counted as a failed attempt: {tasks}"
    );
}

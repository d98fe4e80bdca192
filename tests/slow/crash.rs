//! Crash safety with the real binary: uploads while tasks run, `kill -9` at random moments,
//! restart; then every acknowledged upload is there with the right bytes, no task is left
//! `processing`, all tasks finish, the database is sound and no orphan file remains.
//! Also: SIGTERM drains gracefully.

use crate::common;

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use super::{noise_jpeg, one_at_a_time};
use common::*;
use rand::Rng;
use serde_json::Value;

const ENV: &[(&str, &str)] = &[
    // Long enough for a detect task of a debug build (both models on 4 tiles) to keep its lease
    // on a loaded 2-core machine; a restart requeues the killed tasks whatever the lease.
    ("TRESTLE_QUEUE__LEASE_SECS", "10"),
    ("TRESTLE_QUEUE__POLL_INTERVAL_MS", "50"),
    // Keep the index and match work that follows each upload small.
    ("TRESTLE_MATCHING__FEATURES__MAX_FEATURES", "400"),
    ("TRESTLE_MATCHING__RETRIEVAL__TOP_K", "3"),
    ("TRESTLE_MATCHING__RETRIEVAL__SEQUENCE_NEIGHBOURS", "1"),
];

/// `ENV`, and on a store other API processes may share (`TEST_STORE=postgres`) no grace for
/// the start-up sweep, which otherwise spares young files another process may yet commit.
fn env() -> Vec<(&'static str, &'static str)> {
    let mut env = ENV.to_vec();
    if postgres_wanted() {
        env.push(("TRESTLE_QUEUE__ORPHAN_GRACE_SECS", "0"));
    }
    env
}

/// Each uploader's own photos, in batches of 3; after the last batch it starts again from the
/// first, so later uploads are acknowledged duplicates and the work stays bounded however many
/// cycles run (a long run's release build acknowledged 30 000 distinct photos otherwise).
const BATCHES_PER_UPLOADER: u32 = 10;

/// What one uploader got from one run of the server.
struct Uploaded {
    /// Image id -> sha256 of every photo acknowledged.
    acked: HashMap<i64, String>,
    /// The batch to go on with.
    next: u32,
    /// An answer that was not a success: a killed server closes the connection and answers
    /// nothing, so any status it did send is a refusal the test reports.
    refused: Option<String>,
}

/// Keeps uploading batches until the server dies, from batch `next` of the uploader's round.
async fn upload_until_killed(
    remote: Remote,
    survey: i64,
    uploader: u32,
    mut next: u32,
) -> Uploaded {
    let mut acked = HashMap::new();
    let mut refused = None;
    loop {
        let batch = next % BATCHES_PER_UPLOADER;
        // One detection tile each (512 px): the detect, index and match work stays small. Unlike
        // one another, so matching does not grow with the square of the uploads.
        let photos: Vec<Vec<u8>> = (0..3)
            .map(|i| noise_jpeg(512, 384, uploader * 10_000 + batch * 10 + i))
            .collect();
        let files: Vec<(&str, &[u8])> = photos.iter().map(|p| ("p.jpg", p.as_slice())).collect();
        let Ok(response) = remote.upload(survey, &files).await else {
            break;
        };
        let status = response.status();
        if !status.is_success() {
            let body = response.text().await.unwrap_or_default();
            refused = Some(format!(
                "uploader {uploader}, batch {batch}: {status} {body}"
            ));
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
        next += 1;
    }
    Uploaded {
        acked,
        next,
        refused,
    }
}

async fn count_processing(db: &Path) -> i64 {
    let db = open_store(db.parent().unwrap()).await;
    let pool = db.sqlite().clone();
    let n = sqlx::query_scalar("SELECT COUNT(*) FROM tasks WHERE status = 'processing'")
        .fetch_one(&pool)
        .await
        .unwrap();
    pool.close().await;
    n
}

/// `make test` runs a short form; `CRASH_CYCLES=50 CRASH_UPLOADERS=20` is the long one (docs/reliability.md).
/// Not `TRESTLE_*`: the server would read those as config and refuse them.
fn env_count(name: &str, default: u32) -> u32 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

#[test]
fn kill_nine_while_uploading_loses_nothing_acknowledged() {
    let _suite = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("trestle.db");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut rng = rand::thread_rng();
    // A simulated survey with its truth imported is processed through the crashes too; its
    // chains must come out as those of a clean run on the same photos with the same settings.
    // (10 photos, seed 4: four cracks seen in several photos.)
    let sim = tempfile::tempdir().unwrap();
    simulate_uav(sim.path(), 10, 4);
    let clean_dir = tempfile::tempdir().unwrap();
    let clean = Server::start(clean_dir.path(), &env());
    let clean_asset = rt.block_on(import_survey(&clean, sim.path()));
    rt.block_on(wait_all_finished(&clean));
    let expected = chain_partition(&rt.block_on(export(&clean, clean_asset)));
    drop(clean);
    assert!(!expected.is_empty(), "the simulated survey has chains");
    let mut sim_asset = None;
    let mut acked: HashMap<i64, String> = HashMap::new();
    let mut survey = None;
    let cycles = env_count("CRASH_CYCLES", 6);
    let uploaders = env_count("CRASH_UPLOADERS", 4);
    let mut next_batch = vec![0u32; uploaders as usize];
    // Kills fall 1 s to this long after each start.
    let window_ms = u64::from(env_count("CRASH_WINDOW_MS", 3000).max(1001));
    let mut interrupted = 0;
    for cycle in 0..cycles {
        if cycle > 0 {
            // Started without workers, so what it shows is what start-up recovery left:
            // no task stays `processing` after the crash.
            let mut probe = Server::start(dir.path(), &[("TRESTLE_QUEUE__WORKERS", "0")]);
            let processing = rt.block_on(probe.get_json("/v1/tasks?status=processing"));
            assert_eq!(
                processing["total"], 0,
                "cycle {cycle}: a task was left processing after restart"
            );
            probe.kill9();
        }
        let mut server = Server::start(dir.path(), &env());
        let s = *survey.get_or_insert_with(|| rt.block_on(server.new_survey()));
        // Half-way, when the uploads are mostly duplicates and the queue has room for it, so
        // that the later crashes fall on its matching.
        if cycle == cycles / 2 {
            sim_asset = Some(rt.block_on(import_survey(&server, sim.path())));
        }
        let running: Vec<_> = (0..uploaders)
            .map(|u| {
                rt.spawn(upload_until_killed(
                    server.remote.clone(),
                    s,
                    u,
                    next_batch[u as usize],
                ))
            })
            .collect();
        std::thread::sleep(Duration::from_millis(rng.gen_range(1000..window_ms)));
        server.kill9();
        for (u, running) in running.into_iter().enumerate() {
            let got = rt.block_on(running).unwrap();
            assert!(
                got.refused.is_none(),
                "cycle {cycle}: an upload was refused before the kill: {}\n{}",
                got.refused.unwrap_or_default(),
                server.log_tail()
            );
            acked.extend(got.acked);
            next_batch[u] = got.next;
        }
        interrupted += rt.block_on(count_processing(&db));
    }
    eprintln!(
        "{} uploads acknowledged ({} photos) by {uploaders} uploaders, {interrupted} tasks killed mid-run over {cycles} crashes",
        next_batch.iter().sum::<u32>() * 3,
        acked.len()
    );
    assert!(
        acked.len() >= 10,
        "the test acknowledged too few uploads ({}) to mean anything",
        acked.len()
    );
    assert!(
        interrupted > 0,
        "no crash hit a running task: the test proved nothing about recovery"
    );

    let server = Server::start(dir.path(), &env());
    let sim_asset = sim_asset.expect("imported half-way");
    let sim_left = rt.block_on(async {
        let p = server
            .get_json(&format!("/v1/assets/{sim_asset}/progress"))
            .await;
        p["tasks_pending"].clone()
    });
    let tasks = rt.block_on(wait_all_finished(&server));
    let got = chain_partition(&rt.block_on(export(&server, sim_asset)));
    let sim_tasks = rt.block_on(server.get_json(&format!("/v1/tasks?asset={sim_asset}&limit=1")))
        ["total"]
        .clone();
    eprintln!(
        "the simulated survey: {} chains ({} of several photos); {sim_left} of its {sim_tasks} tasks were left after the last crash",
        got.len(),
        got.iter().filter(|c| c.len() > 1).count()
    );
    assert_eq!(
        got, expected,
        "the simulated survey's chains after the crashes equal those of a clean run"
    );
    rt.block_on(async {
        for (id, sha) in &acked {
            let r = client()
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
        let progress = server.get_json("/v1/assets/1/progress").await;
        assert_eq!(progress["ingested"], progress["images_total"], "{progress}");
        assert_eq!(progress["failed"], 0);
    });
    for t in tasks["items"].as_array().unwrap() {
        assert_eq!(t["status"], "succeeded", "{t}");
    }
    drop(server);

    // The database is sound, the index holds exactly the stored photos, and every file on disk
    // belongs to a row.
    let (integrity, hashes, indexed, images) = rt.block_on(async {
        let db = open_store(db.parent().unwrap()).await;
        let integrity = db.integrity_check().await.unwrap();
        let hashes = trestle::store::images::all_hashes(&db).await.unwrap();
        let ids = |sql: &'static str| {
            let pool = db.sqlite().clone();
            async move {
                let mut v: Vec<i64> = sqlx::query_scalar(sql).fetch_all(&pool).await.unwrap();
                v.sort_unstable();
                v
            }
        };
        let indexed = ids("SELECT image_id FROM image_index").await;
        let images = ids("SELECT id FROM images").await;
        (integrity, hashes, indexed, images)
    });
    assert_eq!(integrity, "ok");
    assert_eq!(indexed, images, "the index holds exactly the stored photos");
    let mut acked_ids: Vec<i64> = acked.keys().copied().collect();
    acked_ids.sort_unstable();
    assert!(
        acked_ids.iter().all(|id| images.binary_search(id).is_ok()),
        "every acknowledged photo is stored"
    );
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
    let _suite = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut server = Server::start(
        dir.path(),
        &[
            ("TRESTLE_QUEUE__SHUTDOWN_GRACE_SECS", "5"),
            ("TRESTLE_QUEUE__WORKERS", "1"),
        ],
    );
    let survey = rt.block_on(server.new_survey());
    let photos: Vec<Vec<u8>> = (0..12).map(|i| jpeg(1600, 1200, 500 + i)).collect();
    let files: Vec<(&str, &[u8])> = photos.iter().map(|p| ("p.jpg", p.as_slice())).collect();
    let status = rt.block_on(server.upload(survey, &files)).unwrap().status();
    assert_eq!(status.as_u16(), 201);
    let started = Instant::now();
    let exit = server.terminate();
    assert!(exit.success(), "SIGTERM exits cleanly: {exit:?}");
    assert!(
        started.elapsed() < scaled(Duration::from_secs(15)),
        "shutdown took {:?}",
        started.elapsed()
    );

    let server = Server::start(dir.path(), &[]);
    let tasks = rt.block_on(wait_all_finished(&server));
    let items = tasks["items"].as_array().unwrap();
    assert_eq!(items.iter().filter(|t| t["kind"] == "ingest").count(), 12);
    assert!(
        items
            .iter()
            .all(|t| t["status"] == "succeeded" && t["attempts"] == 1),
        "a drained task is not counted as a failed attempt: {tasks}"
    );
}

/// Each chain as the set of (file name, bbox) of its members: comparable across runs.
fn chain_partition(
    export: &trestle_core::coco::CocoFile,
) -> std::collections::BTreeSet<Vec<String>> {
    let names: HashMap<i64, &str> = export
        .images
        .iter()
        .map(|i| (i.id, i.file_name.as_str()))
        .collect();
    let mut chains: HashMap<i64, Vec<String>> = HashMap::new();
    for a in &export.annotations {
        if let Some(d) = a.defect_id {
            chains
                .entry(d)
                .or_default()
                .push(format!("{}:{:?}", names[&a.image_id], a.bbox));
        }
    }
    chains
        .into_values()
        .map(|mut m| {
            m.sort();
            m
        })
        .collect()
}

async fn export(remote: &Remote, asset: i64) -> trestle_core::coco::CocoFile {
    serde_json::from_value(remote.get_json(&format!("/v1/assets/{asset}/export")).await).unwrap()
}

#[test]
fn a_restart_in_the_middle_changes_no_result() {
    let _suite = one_at_a_time();
    let sim = tempfile::tempdir().unwrap();
    simulate_uav(sim.path(), 8, 9);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let export_of = |server: &Server, asset: i64| -> trestle_core::coco::CocoFile {
        rt.block_on(async {
            wait_all_finished(server).await;
            export(server, asset).await
        })
    };

    let clean_dir = tempfile::tempdir().unwrap();
    let clean = Server::start(clean_dir.path(), &[]);
    let asset = rt.block_on(import_survey(&clean, sim.path()));
    let expected = chain_partition(&export_of(&clean, asset));
    drop(clean);
    assert!(!expected.is_empty(), "the survey has chains");

    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(dir.path(), &[]);
    let asset = rt.block_on(import_survey(&server, sim.path()));
    // Mid-way through indexing and matching.
    std::thread::sleep(Duration::from_millis(1500));
    let pending = rt.block_on(server.get_json("/v1/tasks?status=enqueued"))["total"]
        .as_i64()
        .unwrap();
    server.kill9();
    let server = Server::start(dir.path(), &[]);
    let got = chain_partition(&export_of(&server, asset));
    eprintln!("killed with {pending} tasks enqueued");
    assert_eq!(
        got, expected,
        "the chains after a crash and restart equal those of a clean run"
    );
}

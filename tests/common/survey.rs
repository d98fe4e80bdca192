//! Surveys to test with: real photos where ../shared/data is there, simulated flights, imports.

use std::path::Path;

use axum::http::StatusCode;
use serde_json::{json, Value};

use super::*;

pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// Real inspection photos, when ../shared/data is there.
pub fn shared_photos(sub: &str, n: usize) -> Option<Vec<(String, Vec<u8>)>> {
    let dir = repo().join("../shared/data").join(sub);
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    paths.sort();
    let photos: Vec<_> = paths
        .into_iter()
        .filter(|p| {
            p.extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("png"))
        })
        .take(n)
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    (!photos.is_empty()).then_some(photos)
}

/// A simulated UAV survey uploaded to a new asset with its truth detections imported, all
/// tasks finished: (asset id, survey id, the simulation's folder).
pub async fn simulated_asset(
    app: &TestApp,
    photos: usize,
    seed: u64,
) -> (i64, i64, tempfile::TempDir) {
    let sim = simulated_flight(photos, seed).await;
    let asset = app.new_asset("simulated").await;
    let names: Vec<String> = (1..=photos).map(|i| format!("uav_{i:04}.jpg")).collect();
    let survey = external_survey(app, asset, sim.path(), &names, "2024-05-01").await;
    (asset, survey, sim)
}

/// Uploads the named photos of a simulation into a new `detection: external` survey, imports
/// the truth for them and waits for every task: the survey id.
pub async fn external_survey(
    app: &TestApp,
    asset: i64,
    sim: &Path,
    names: &[String],
    captured_on: &str,
) -> i64 {
    external_survey_of(app, asset, sim, names, captured_on, "uav").await
}

/// [`external_survey`] with the survey's `source` (`uav` or `manual`).
pub async fn external_survey_of(
    app: &TestApp,
    asset: i64,
    sim: &Path,
    names: &[String],
    captured_on: &str,
    source: &str,
) -> i64 {
    let survey = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": captured_on, "captured_on": captured_on, "source": source, "detection": "external"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let bytes: Vec<(String, Vec<u8>)> = names
        .iter()
        .map(|n| {
            (
                n.clone(),
                std::fs::read(sim.join("photos").join(n)).unwrap(),
            )
        })
        .collect();
    let files: Vec<(&str, &[u8])> = bytes
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let up = app.upload(survey, &files).await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    let truth: trestle_core::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.join("truth.json")).unwrap()).unwrap();
    let import = app
        .post(
            &format!("/v1/surveys/{survey}/detections"),
            serde_json::to_value(&truth).unwrap(),
        )
        .await;
    assert_eq!(import.status, StatusCode::ACCEPTED, "{:?}", import.json());
    app.wait_idle(asset).await;
    survey
}

/// Simulates a small UAV survey (800×600 photos) into `dir`.
/// A simulated UAV flight in a new temporary folder (photos `uav_0001.jpg`, … and truth).
pub async fn simulated_flight(photos: usize, seed: u64) -> tempfile::TempDir {
    let sim = tempfile::tempdir().unwrap();
    let dir = sim.path().to_path_buf();
    tokio::task::spawn_blocking(move || simulate_uav(&dir, photos, seed))
        .await
        .unwrap();
    sim
}

pub fn simulate_uav(dir: &Path, photos: usize, seed: u64) {
    simulate_uav_listing(dir, photos, seed, 0.15);
}

/// Every pair of the flight `simulated_flight(photos, seed)` whose footprints overlap at all.
pub async fn flight_overlaps(photos: usize, seed: u64) -> trestle_lab::eval::OverlapTruth {
    let sim = tempfile::tempdir().unwrap();
    let dir = sim.path().to_path_buf();
    tokio::task::spawn_blocking(move || simulate_uav_listing(&dir, photos, seed, 1e-6))
        .await
        .unwrap();
    serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap()
}

/// A flight listing the pairs that share at least `min_overlap` of the smaller footprint.
fn simulate_uav_listing(dir: &Path, photos: usize, seed: u64, min_overlap: f64) {
    simulate_uav_with(dir, photos, seed, min_overlap, (0.7, 0.6));
}

/// A flight with the given forward and side overlap between neighbouring photos.
pub fn simulate_uav_with(
    dir: &Path,
    photos: usize,
    seed: u64,
    min_overlap: f64,
    (forward_overlap, side_overlap): (f64, f64),
) {
    let options = trestle_lab::simulate::Options {
        mode: trestle_lab::simulate::Mode::Uav,
        out: dir.to_path_buf(),
        photos,
        seed,
        width: 800,
        height: 600,
        forward_overlap,
        side_overlap,
        years: 1,
        min_overlap,
        source: vec![],
        source_root: std::path::PathBuf::new(),
        source_mm_per_px: 1.0,
        layout: trestle_lab::simulate::Layout::Grid,
        passes: 1,
    };
    trestle_lab::simulate::run(&options).unwrap();
}

/// Uploads one photo to a new asset's `detection: model` survey and waits for every task: the
/// image id and its detections.
pub async fn detections_of(app: &TestApp, name: &str, photo: &[u8]) -> (i64, Value) {
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let r = app.upload(survey, &[(name, photo)]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    let image_id = r.json()["files"][0]["image_id"].as_i64().unwrap();
    app.wait_idle(asset).await;
    let list = app
        .get(&format!("/v1/images/{image_id}/detections"))
        .await
        .json();
    (image_id, list)
}

/// A new asset with a survey of the simulated photos in `sim`, their truth detections imported
/// (`detection: external`); returns the asset id.
pub async fn import_survey(server: &Server, sim: &Path) -> i64 {
    let asset = server
        .post_json("/v1/assets", serde_json::json!({"name": "bridge"}))
        .await["id"]
        .as_i64()
        .unwrap();
    let survey = server
        .post_json(
            &format!("/v1/assets/{asset}/surveys"),
            serde_json::json!({"name": "s", "captured_on": "2024-05-01", "source": "uav", "detection": "external"}),
        )
        .await["id"]
        .as_i64()
        .unwrap();
    let truth: trestle_core::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.join("truth.json")).unwrap()).unwrap();
    let photos: Vec<(String, Vec<u8>)> = truth
        .images
        .iter()
        .map(|i| {
            (
                i.file_name.clone(),
                std::fs::read(sim.join("photos").join(&i.file_name)).unwrap(),
            )
        })
        .collect();
    let files: Vec<(&str, &[u8])> = photos
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let r = server.upload(survey, &files).await.unwrap();
    let status = r.status();
    assert!(
        status.is_success(),
        "the survey's photos were refused: {status} {}\n{}",
        r.text().await.unwrap_or_default(),
        server.log_tail()
    );
    let r = client()
        .post(server.url(&format!("/v1/surveys/{survey}/detections")))
        .bearer_auth(&server.key)
        .json(&truth)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    asset
}

/// Each chain as the set of (file name, detection bbox) it joins: comparable across runs.
pub async fn chain_sets(server: &Server, asset: i64) -> std::collections::BTreeSet<Vec<String>> {
    let list = server
        .get_json(&format!("/v1/assets/{asset}/chains?limit=1000"))
        .await;
    let mut out = std::collections::BTreeSet::new();
    for chain in list["items"].as_array().unwrap() {
        let full = server
            .get_json(&format!("/v1/chains/{}", chain["id"]))
            .await;
        let mut members: Vec<String> = full["occurrences"]
            .as_array()
            .unwrap()
            .iter()
            .map(|o| format!("{} {}", o["file_name"], o["detection"]["bbox"]))
            .collect();
        members.sort();
        out.insert(members);
    }
    out
}

/// How many tasks a process finished, from its `/metrics`.
pub async fn tasks_run(metrics_at: &str) -> f64 {
    let text = client()
        .get(format!("{metrics_at}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .filter(|l| l.starts_with("trestle_task_duration_seconds_count"))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

//! End to end: a simulated survey with its truth imported yields the truth's chains.

mod common;

use common::*;

#[tokio::test]
async fn simulated_survey_chains_match_the_truth() {
    let app = TestApp::start().await;
    let (asset, _survey, sim) = simulated_asset(&app, 6, 5).await;
    let progress = app
        .get(&format!("/v1/assets/{asset}/progress"))
        .await
        .json();
    let overlaps = app
        .get(&format!("/v1/assets/{asset}/overlaps"))
        .await
        .json();
    let matches = app.get(&format!("/v1/assets/{asset}/matches")).await.json();
    let tasks = app
        .get(&format!("/v1/tasks?asset={asset}&status=failed"))
        .await
        .json();
    eprintln!("{progress}\n{overlaps}\n{matches}\n{tasks}");
    let export: trestle::coco::CocoFile =
        serde_json::from_slice(&app.get(&format!("/v1/assets/{asset}/export")).await.body).unwrap();
    let truth: trestle::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.path().join("truth.json")).unwrap()).unwrap();
    let overlap_truth: trestle::eval::OverlapTruth =
        serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap();
    let report = trestle::eval::evaluate(&truth, &export, Some(&overlap_truth)).unwrap();
    eprintln!("{}", report.table());
    assert!(report.chains.recall >= 0.8, "{}", report.table());
    assert!(report.chains.precision >= 0.8, "{}", report.table());
}

/// Uploads the named photos of a simulation into a new external survey and imports their truth.
async fn survey_of(
    app: &TestApp,
    asset: i64,
    sim: &std::path::Path,
    names: &[String],
    captured_on: &str,
) -> i64 {
    use axum::http::StatusCode;
    let survey = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            serde_json::json!({"name": captured_on, "captured_on": captured_on, "source": "uav", "detection": "external"}),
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
    assert_eq!(app.upload(survey, &files).await.status, StatusCode::CREATED);
    let truth: trestle::coco::CocoFile =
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

#[tokio::test]
async fn a_later_survey_extends_existing_chains() {
    let sim = tempfile::tempdir().unwrap();
    let dir = sim.path().to_path_buf();
    tokio::task::spawn_blocking(move || simulate_uav(&dir, 8, 5))
        .await
        .unwrap();
    let names: Vec<String> = (1..=8).map(|i| format!("uav_{i:04}.jpg")).collect();
    let app = TestApp::start().await;
    let asset = app
        .post("/v1/assets", serde_json::json!({"name": "bridge"}))
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let first = survey_of(&app, asset, sim.path(), &names[..5], "2024-05-01").await;
    let before = app.get(&format!("/v1/assets/{asset}/chains")).await.json();
    let before: Vec<(i64, i64)> = before["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| (c["id"].as_i64().unwrap(), c["size"].as_i64().unwrap()))
        .collect();
    assert!(!before.is_empty(), "the first survey has chains");

    let second = survey_of(&app, asset, sim.path(), &names[5..], "2025-05-01").await;
    let after = app.get(&format!("/v1/assets/{asset}/chains")).await.json();
    let after: Vec<&serde_json::Value> = after["items"].as_array().unwrap().iter().collect();
    let mut grew = 0;
    for (id, size) in &before {
        let chain = after
            .iter()
            .find(|c| c["id"] == *id)
            .unwrap_or_else(|| panic!("chain {id} kept its id"));
        assert!(chain["size"].as_i64().unwrap() >= *size);
        if chain["survey_ids"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s == second)
        {
            grew += 1;
            let detail = app.get(&format!("/v1/chains/{id}")).await.json();
            assert_eq!(detail["first_seen"], "2024-05-01");
            assert_eq!(detail["last_seen"], "2025-05-01");
            assert_eq!(detail["growth"].as_array().unwrap().len(), 2, "{detail}");
        }
        assert!(chain["survey_ids"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s == first));
    }
    assert!(
        grew > 0,
        "a defect seen again a year later joins its existing chain"
    );
}

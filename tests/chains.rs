//! End to end: a simulated survey with its truth imported yields the truth's chains, and a
//! later survey extends them.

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
    assert_eq!(
        (progress["matched"].as_i64(), progress["failed"].as_i64()),
        (Some(6), Some(0)),
        "{progress}"
    );
    let export: trestle::coco::CocoFile =
        serde_json::from_slice(&app.get(&format!("/v1/assets/{asset}/export")).await.body).unwrap();
    let truth: trestle::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.path().join("truth.json")).unwrap()).unwrap();
    let overlap_truth: trestle::eval::OverlapTruth =
        serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap();
    let report = trestle::eval::evaluate(&truth, &export, Some(&overlap_truth)).unwrap();
    assert!(
        report.chains.recall >= 0.8 && report.chains.precision >= 0.8,
        "{}",
        report.table()
    );
    assert!(
        report.pairwise.unwrap().precision >= 0.95,
        "{}",
        report.table()
    );
    // Retrieval scored the pairs with both the bag of words and the CNN descriptor.
    let overlaps = app
        .get(&format!("/v1/assets/{asset}/overlaps"))
        .await
        .json();
    let items = overlaps["items"].as_array().unwrap();
    assert!(!items.is_empty());
    for o in items {
        let (sift, cnn) = (o["s_sift"].as_f64(), o["s_cnn"].as_f64());
        assert!(sift.is_some_and(|s| (0.0..=1.0001).contains(&s)), "{o}");
        assert!(cnn.is_some_and(|s| (-1.0..=1.0001).contains(&s)), "{o}");
    }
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
    let first = external_survey(&app, asset, sim.path(), &names[..5], "2024-05-01").await;
    let before = app.get(&format!("/v1/assets/{asset}/chains")).await.json();
    let before: Vec<(i64, i64)> = before["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| (c["id"].as_i64().unwrap(), c["size"].as_i64().unwrap()))
        .collect();
    assert!(!before.is_empty(), "the first survey has chains");

    let second = external_survey(&app, asset, sim.path(), &names[5..], "2025-05-01").await;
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

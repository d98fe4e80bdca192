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

//! Retrieval on real zoomed pairs: uav75 train + val, whose true overlaps (docs/bench/uav75-pairs.json,
//! verified homographies) include close-ups at 1.5–3.2×. Skipped with a message where
//! ../shared/data is absent.

use crate::common;

use common::*;
use trestle_core::coco::CocoFile;
use trestle_lab::eval::{overlap_score, OverlapTruth};

type Pairs = Vec<(String, String)>;

/// The survey's verified overlaps as file-name pairs, and how many true ones they recall.
async fn verified_overlaps(both_ways: bool, zoom: bool) -> Option<(Pairs, usize, usize)> {
    let (found, recalled, truth, _) = overlaps(both_ways, zoom).await?;
    Some((found, recalled, truth))
}

/// uav75 train + val written as a survey (photos and truth.json, `bench::pairs::prepare`);
/// None, with a message, where ../shared/data is absent.
fn uav75_survey() -> Option<tempfile::TempDir> {
    let data = repo().join("../shared/data");
    if !data.join("uav75").is_dir() {
        eprintln!("skipping: {} is absent", data.join("uav75").display());
        return None;
    }
    let sim = tempfile::tempdir().unwrap();
    trestle_lab::bench::pairs::prepare(
        &repo().join("docs/bench/uav75-pairs.json"),
        &data,
        sim.path(),
    )
    .unwrap();
    Some(sim)
}

/// The verified overlaps, how many true ones they recall, and every pair matched (tried),
/// verified or not.
async fn overlaps(both_ways: bool, zoom: bool) -> Option<(Pairs, usize, usize, Pairs)> {
    let sim = uav75_survey()?;
    let app = TestApp::start_with(|c| {
        c.matching.retrieval.both_ways = both_ways;
        if !zoom {
            c.matching.retrieval.zoom_top_k = 0;
        }
    })
    .await;
    let asset = app.new_asset("uav75").await;
    let truth: CocoFile =
        serde_json::from_slice(&std::fs::read(sim.path().join("truth.json")).unwrap()).unwrap();
    // DSC00560b comes last, in a survey of its own once the others are matched: the order in
    // which it ranks DSC00553 20th and DSC00553 ranks it first (photos indexed side by side
    // would otherwise come in either order).
    let last = "val_DSC00560b.jpg".to_string();
    let names: Vec<String> = truth
        .images
        .iter()
        .map(|i| i.file_name.clone())
        .filter(|n| *n != last)
        .collect();
    external_survey(&app, asset, sim.path(), &names, "2019-06-01").await;
    external_survey(&app, asset, sim.path(), &[last], "2019-06-02").await;
    let export: CocoFile =
        serde_json::from_slice(&app.get(&format!("/v1/assets/{asset}/export")).await.body).unwrap();
    let name: std::collections::HashMap<i64, &str> = export
        .images
        .iter()
        .map(|i| (i.id, i.file_name.as_str()))
        .collect();
    let found: Vec<(String, String)> = export
        .overlaps
        .unwrap_or_default()
        .iter()
        .map(|(a, b)| (name[a].to_string(), name[b].to_string()))
        .collect();
    let overlaps: OverlapTruth =
        serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap();
    let score = overlap_score(
        &overlaps,
        found.iter().map(|(a, b)| (a.as_str(), b.as_str())),
    );
    let rows: Vec<(i64, i64)> =
        sqlx::query_as("SELECT image_a, image_b FROM overlaps WHERE asset_id = ?")
            .bind(asset)
            .fetch_all(app.service.state.app.db.sqlite())
            .await
            .unwrap();
    let tried = rows
        .iter()
        .map(|(a, b)| (name[a].to_string(), name[b].to_string()))
        .collect();
    Some((found, score.recalled, score.truth, tried))
}

fn has(found: &[(String, String)], a: &str, b: &str) -> bool {
    found
        .iter()
        .any(|(x, y)| (x == a && y == b) || (x == b && y == a))
}

#[tokio::test]
async fn a_close_up_is_found_from_either_photo_of_a_real_zoomed_pair() {
    let Some((found, recalled, truth, tried)) = overlaps(true, true).await else {
        return;
    };
    // DSC00560b shows part of DSC00553 at 1.5× and of DSC00565 at 2×; indexed after them, it
    // ranks neither among its 12 best, while each of them ranks it within theirs (DSC00553
    // first): only the look back from the earlier photos finds these pairs.
    // The true pairs up to 2.5× are all tried: 1.3×, 1.5×, 2× and 2.25×. All but the 2× one
    // verify in every run; that one (26 inliers, one photo's label leaving out a crack) verifies
    // in some runs and not in others, as the order the photos are matched in varies.
    for (a, b) in [
        ("train_DSC00553.jpg", "train_DSC00565.jpg"),
        ("train_DSC00553.jpg", "val_DSC00560b.jpg"),
        ("train_DSC00565.jpg", "val_DSC00560b.jpg"),
        ("train_DSC00552b.jpg", "train_DSC00578.jpg"),
    ] {
        assert!(has(&tried, a, b), "{a} and {b} not tried: {tried:?}");
        if b != "val_DSC00560b.jpg" || a == "train_DSC00553.jpg" {
            assert!(has(&found, a, b), "{a} and {b} not verified: {found:?}");
        }
    }
    // And two of the five beyond 2.5×: 6 of the 9.
    assert!(recalled >= 6, "{recalled} of {truth} true pairs verified");

    // Looking from the new photo only and comparing whole photos only, DSC00560b does not choose
    // DSC00553, and the asset's pair budget is spent, so nothing tries the pair later.
    let Some((one_way, recalled_one_way, _)) = verified_overlaps(false, false).await else {
        return;
    };
    assert!(!has(&one_way, "train_DSC00553.jpg", "val_DSC00560b.jpg"));
    assert!(
        recalled_one_way < recalled,
        "{recalled_one_way} against {recalled}"
    );
}

#[tokio::test]
async fn a_close_up_at_2_5x_of_a_real_photo_is_within_its_top_k() {
    let Some(sim) = uav75_survey() else { return };
    // A part of DSC00553 (1/2.5 of each side, a sixth of its area) enlarged to the photo's size:
    // the close-up an inspector takes of a crack after the overview.
    let overview = "train_DSC00553.jpg";
    let photo = image::open(sim.path().join("photos").join(overview))
        .unwrap()
        .to_rgb8();
    let (w, h) = photo.dimensions();
    let (cw, ch) = ((f64::from(w) / 2.5) as u32, (f64::from(h) / 2.5) as u32);
    let part = image::imageops::crop_imm(&photo, w * 3 / 10, h * 35 / 100, cw, ch).to_image();
    let close_up = image::imageops::resize(&part, w, h, image::imageops::FilterType::Triangle);
    // In a hand-held survey of its own, with no detections imported (its matching waits for the
    // import).
    let name = "close_up_2_5x.jpg".to_string();
    let later = tempfile::tempdir().unwrap();
    std::fs::create_dir(later.path().join("photos")).unwrap();
    std::fs::write(
        later.path().join("photos").join(&name),
        trestle_lab::simulate::render::encode_jpeg(&close_up, 92),
    )
    .unwrap();
    let none = serde_json::json!({
        "images": [{"id": 1, "file_name": name, "width": w, "height": h}],
        "annotations": [],
    });
    std::fs::write(later.path().join("truth.json"), none.to_string()).unwrap();

    let app = TestApp::start().await;
    let asset = app.new_asset("uav75").await;
    let truth: CocoFile =
        serde_json::from_slice(&std::fs::read(sim.path().join("truth.json")).unwrap()).unwrap();
    let names: Vec<String> = truth.images.iter().map(|i| i.file_name.clone()).collect();
    external_survey(&app, asset, sim.path(), &names, "2019-06-01").await;
    external_survey_of(
        &app,
        asset,
        later.path(),
        std::slice::from_ref(&name),
        "2019-06-02",
        "manual",
    )
    .await;

    let pool = app.service.state.app.db.sqlite();
    let photos = trestle::store::images::for_asset(pool, asset)
        .await
        .unwrap();
    let of = |n: &str| photos.iter().find(|i| i.file_name == n).unwrap().clone();
    let (overview, close_up) = (of(overview), of(&name));
    let mut db = app.service.state.app.db.read().await.unwrap();
    let cfg = &app.service.state.app.config.matching;
    let scorer = trestle::jobs::retrieval::Scorer::load(&mut db, asset, cfg)
        .await
        .unwrap();
    let others: Vec<_> = photos
        .iter()
        .filter(|i| i.id != overview.id)
        .cloned()
        .collect();
    // Retrieval's own ranking from the overview (standardised, fused scores; the close-up is in
    // a survey of its own, so no capture-sequence neighbour brings it in).
    let survey: Vec<_> = trestle::store::images::for_survey(pool, overview.survey_id)
        .await
        .unwrap()
        .iter()
        .map(trestle::jobs::retrieval::place)
        .collect();
    let ranking = trestle::jobs::retrieval::ranking(cfg);
    let chosen: Vec<i64> = scorer
        .choose(&overview, &others, &survey, &ranking)
        .iter()
        .map(|s| s.image_id)
        .collect();
    let mut by_s = scorer.scores(&overview, &others, cfg.retrieval.alpha);
    let rank_by = |key: &dyn Fn(&trestle::jobs::retrieval::Scores) -> Option<f64>| {
        let mine = by_s
            .iter()
            .find(|s| s.image_id == close_up.id)
            .and_then(key);
        by_s.iter().filter(|s| key(s) > mine).count() + 1
    };
    let (by_sift, by_cnn) = (rank_by(&|s| s.s_sift), rank_by(&|s| s.s_cnn));
    by_s.sort_by(|a, b| b.s.unwrap_or(0.0).total_cmp(&a.s.unwrap_or(0.0)));
    let rank = by_s.iter().position(|s| s.image_id == close_up.id).unwrap() + 1;
    assert!(
        chosen.contains(&close_up.id),
        "the close-up is not among its overview's {} candidates (of {}, raw S ranks it {rank}, S_SIFT {by_sift}, S_CNN {by_cnn})",
        chosen.len(),
        by_s.len()
    );
    // And the pair is verified.
    let row: Option<(i64, i64, i64)> = sqlx::query_as(
        "SELECT tentative, inliers, predicted FROM overlaps WHERE image_a = ? AND image_b = ?",
    )
    .bind(overview.id.min(close_up.id))
    .bind(overview.id.max(close_up.id))
    .fetch_optional(pool)
    .await
    .unwrap();
    let export: CocoFile =
        serde_json::from_slice(&app.get(&format!("/v1/assets/{asset}/export")).await.body).unwrap();
    let ids = (overview.id.min(close_up.id), overview.id.max(close_up.id));
    assert!(
        export.overlaps.unwrap_or_default().contains(&ids),
        "the overview and its close-up are not verified: (tentative, inliers, predicted) {row:?}"
    );

    // S_zoom is scored for the pair with the hand-held close-up, and by default not for two
    // photos of the drone survey; `matching.retrieval.zoom_all_surveys` scores it for those too.
    let drone: Vec<_> = others
        .iter()
        .filter(|i| i.survey_id == overview.survey_id)
        .cloned()
        .collect();
    let zoom_of = |scorer: &trestle::jobs::retrieval::Scorer, photos: &[_]| {
        scorer
            .score(&overview, photos)
            .iter()
            .filter(|p| p.s_zoom.is_some())
            .count()
    };
    assert_eq!(zoom_of(&scorer, std::slice::from_ref(&close_up)), 1);
    assert_eq!(zoom_of(&scorer, &drone), 0);
    let mut every = cfg.clone();
    every.retrieval.zoom_all_surveys = true;
    let scorer = trestle::jobs::retrieval::Scorer::load(&mut db, asset, &every)
        .await
        .unwrap();
    assert_eq!(zoom_of(&scorer, &drone), drone.len());
}

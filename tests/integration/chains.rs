//! End to end: a simulated survey with its truth imported yields the truth's chains, and a
//! later survey extends them.

use crate::common;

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
    let export: trestle_core::coco::CocoFile =
        serde_json::from_slice(&app.get(&format!("/v1/assets/{asset}/export")).await.body).unwrap();
    let truth: trestle_core::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.path().join("truth.json")).unwrap()).unwrap();
    let overlap_truth: trestle_lab::eval::OverlapTruth =
        serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap();
    let report = trestle_lab::eval::evaluate(&truth, &export, Some(&overlap_truth)).unwrap();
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
    let sim = simulated_flight(8, 5).await;
    let names: Vec<String> = (1..=8).map(|i| format!("uav_{i:04}.jpg")).collect();
    let app = TestApp::start().await;
    let asset = app.new_asset("bridge").await;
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

/// The pairs the closure still asks the asset to match, under `matching`.
async fn pending(
    app: &TestApp,
    asset: i64,
    matching: &trestle::config::MatchingConfig,
) -> Vec<(i64, i64)> {
    let mut tx = app.service.state.app.db.write().await.unwrap();
    trestle::jobs::close_graph::pending_pairs(&mut tx, asset, matching)
        .await
        .unwrap()
}

/// Queues a task of `kind` for the asset (and a photo, with a payload) in `tx`.
async fn enqueue(
    app: &TestApp,
    tx: &mut trestle::store::Tx,
    kind: trestle::jobs::TaskKind,
    asset: i64,
    image: Option<i64>,
    payload: serde_json::Value,
) {
    let mut task = app.service.state.app.new_task(kind);
    task.asset_id = Some(asset);
    task.image_id = image;
    task.payload = payload;
    trestle::store::tasks::enqueue(tx, &task).await.unwrap();
}

/// Matched pairs (a, b) of the asset and which were verified.
async fn pairs(app: &TestApp, asset: i64) -> Vec<(i64, i64, bool)> {
    let o = app
        .get(&format!("/v1/assets/{asset}/overlaps?limit=1000"))
        .await
        .json();
    o["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["image_a"].as_i64().unwrap(),
                p["image_b"].as_i64().unwrap(),
                p["verified"].as_bool().unwrap(),
            )
        })
        .collect()
}

#[tokio::test]
async fn closing_the_overlap_graph_finds_the_pairs_retrieval_skipped() {
    // Retrieval limited to the two previous photos in the flight.
    let narrow = |c: &mut trestle::config::Config| {
        c.matching.retrieval.top_k = 0;
        c.matching.retrieval.zoom_top_k = 0;
        c.matching.retrieval.sequence_neighbours = 2;
    };
    let open = TestApp::start_with(|c| {
        narrow(c);
        c.matching.closure.transitive = false;
    })
    .await;
    let (asset, _, _sim) = simulated_asset(&open, 6, 5).await;
    let without = pairs(&open, asset).await;
    assert!(without.iter().all(|(a, b, _)| b - a <= 2), "{without:?}");

    let closed = TestApp::start_with(narrow).await;
    let (asset, _, _sim) = simulated_asset(&closed, 6, 5).await;
    let with = pairs(&closed, asset).await;
    let skipped: Vec<_> = with.iter().filter(|(a, b, _)| b - a > 2).collect();
    assert!(
        skipped.iter().any(|p| p.2),
        "no verified pair beyond the sequence neighbours: {with:?}"
    );
    // The closure is complete: no two photos with a verified partner in common are unmatched.
    let left = pending(&closed, asset, &closed.service.state.app.config.matching).await;
    assert!(left.is_empty(), "{left:?}");
    // Every consecutive pair is still there, with the same verdict.
    for p in &without {
        assert!(with.contains(p), "{p:?} lost");
    }
}

/// Matched pairs by file name (the smaller first), and whether each was verified.
async fn named_pairs(app: &TestApp, asset: i64, surveys: &[i64]) -> Vec<(String, String, bool)> {
    let mut names: std::collections::HashMap<i64, String> = Default::default();
    for survey in surveys {
        let list = app
            .get(&format!("/v1/surveys/{survey}/images?limit=1000"))
            .await
            .json();
        for i in list["items"].as_array().unwrap() {
            let name = i["file_name"].as_str().unwrap().to_string();
            names.insert(i["id"].as_i64().unwrap(), name);
        }
    }
    let mut out: Vec<(String, String, bool)> = pairs(app, asset)
        .await
        .into_iter()
        .map(|(a, b, verified)| {
            let (a, b) = (names[&a].clone(), names[&b].clone());
            (a.clone().min(b.clone()), a.max(b), verified)
        })
        .collect();
    out.sort();
    out
}

/// A 12-photo flight as two surveys, the last 3 photos a year after the first 9: the pairs of
/// the later photos, by name.
async fn later_pairs(app: &TestApp, sim: &std::path::Path) -> Vec<(String, String, bool)> {
    let names: Vec<String> = (1..=12).map(|i| format!("uav_{i:04}.jpg")).collect();
    let asset = app.new_asset("bridge").await;
    let first = external_survey(app, asset, sim, &names[..9], "2024-05-01").await;
    let second = external_survey(app, asset, sim, &names[9..], "2025-05-01").await;
    let later = &names[9..];
    named_pairs(app, asset, &[first, second])
        .await
        .into_iter()
        .filter(|(a, b, _)| later.contains(a) || later.contains(b))
        .collect()
}

#[tokio::test]
async fn candidates_the_verified_photos_place_apart_are_skipped() {
    let sim = simulated_flight(12, 5).await;
    // Every earlier photo is a candidate and nothing but retrieval proposes pairs. A small
    // flight's photos nearly all overlap, so the rule asks for half of a footprint here, to give
    // the placement something to skip.
    let all = |c: &mut trestle::config::Config| {
        c.matching.retrieval.top_k = 1000;
        c.matching.closure.transitive = false;
        c.matching.closure.transitive_min_overlap = 0.5;
        c.matching.closure.transitive_defects = false;
    };
    let every = TestApp::start_with(|c| {
        all(c);
        c.matching.closure.skip_placed_apart = false;
    })
    .await;
    let every = later_pairs(&every, sim.path()).await;
    // Each of the 3 later photos with the 9 earlier ones, and with each other.
    assert_eq!(every.len(), 3 * 9 + 3, "{every:?}");

    let placed = TestApp::start_with(all).await;
    let placed = later_pairs(&placed, sim.path()).await;
    assert!(
        placed.len() < every.len() * 3 / 4,
        "{} of {} pairs matched: {placed:?}",
        placed.len(),
        every.len()
    );
    // Nothing that truly overlaps more than the rule asks for is lost.
    let truth: trestle_lab::eval::OverlapTruth =
        serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap();
    let mut kept = 0;
    for p in truth.pairs.iter().filter(|p| p.overlap >= 0.6) {
        let (a, b) = (p.a.clone().min(p.b.clone()), p.a.clone().max(p.b.clone()));
        let verified = (a, b, true);
        if every.contains(&verified) {
            assert!(
                placed.contains(&verified),
                "{verified:?} ({:.2} overlap) lost: {placed:?}",
                p.overlap
            );
            kept += 1;
        }
    }
    assert!(kept >= 3, "only {kept} later pairs overlap by 60 % or more");
}

#[tokio::test]
async fn pairs_the_placement_predicts_are_matched_again_under_the_prediction() {
    let sim = simulated_flight(12, 5).await;
    let names: Vec<String> = (1..=12).map(|i| format!("uav_{i:04}.jpg")).collect();
    // A strict ratio test: against the whole photo, few true matches of the wider pairs stand
    // out from the repeated concrete texture; against a neighbourhood more do. (Measured on
    // this flight: 19-20 pairs verified plain, 24 guided.)
    let strict = |c: &mut trestle::config::Config| c.matching.verify.ratio = 0.4;
    let run = |guided: bool| {
        let names = names.clone();
        let dir = sim.path().to_path_buf();
        async move {
            let app = TestApp::start_with(|c| {
                strict(c);
                c.matching.closure.guided = guided;
            })
            .await;
            let asset = app.new_asset("bridge").await;
            let survey = external_survey(&app, asset, &dir, &names, "2024-05-01").await;
            named_pairs(&app, asset, &[survey]).await
        }
    };
    let plain = run(false).await;
    let guided = run(true).await;
    let verified = |pairs: &[(String, String, bool)]| -> Vec<(String, String)> {
        pairs
            .iter()
            .filter(|p| p.2)
            .map(|(a, b, _)| (a.clone(), b.clone()))
            .collect()
    };
    let (plain, guided) = (verified(&plain), verified(&guided));
    let gained: Vec<_> = guided.iter().filter(|p| !plain.contains(p)).collect();
    assert!(
        gained.len() >= 2,
        "guided matching verified {} pairs against {} plain; gained {gained:?}",
        guided.len(),
        plain.len()
    );
    // Every pair it gains truly overlaps (if only by a sliver: the truth file lists 15 % up).
    let truth = flight_overlaps(12, 5).await;
    let overlapping: Vec<(String, String)> = truth
        .pairs
        .iter()
        .map(|p| (p.a.clone().min(p.b.clone()), p.a.clone().max(p.b.clone())))
        .collect();
    for p in &gained {
        assert!(
            overlapping.contains(p),
            "{p:?} verified, but does not overlap"
        );
    }
}

#[tokio::test]
async fn retrieval_reaches_further_for_photos_that_verified_nothing() {
    // Retrieval proposes nothing (no top-k, no sequence neighbours), so every photo verifies
    // nothing when it is matched and nothing places it for the closure.
    let blind = |isolated_top_k: usize| {
        move |c: &mut trestle::config::Config| {
            c.matching.retrieval.top_k = 0;
            c.matching.retrieval.zoom_top_k = 0;
            c.matching.retrieval.sequence_neighbours = 0;
            c.matching.retrieval.isolated_top_k = isolated_top_k;
        }
    };
    let off = TestApp::start_with(blind(0)).await;
    let (asset, _, _sim) = simulated_asset(&off, 6, 5).await;
    assert!(pairs(&off, asset).await.is_empty());
    // The reach waits for a quiet asset: with a match of it still queued, it asks for nothing.
    let mut reaching = off.service.state.app.config.matching.clone();
    reaching.retrieval.isolated_top_k = 2;
    assert!(!pending(&off, asset, &reaching).await.is_empty());
    let mut tx = off.service.state.app.db.write().await.unwrap();
    enqueue(
        &off,
        &mut tx,
        trestle::jobs::TaskKind::Match,
        asset,
        None,
        serde_json::json!({}),
    )
    .await;
    let busy = trestle::jobs::close_graph::pending_pairs(&mut tx, asset, &reaching)
        .await
        .unwrap();
    assert!(
        busy.is_empty(),
        "reached while a match was queued: {busy:?}"
    );
    drop(tx);

    let on = TestApp::start_with(blind(2)).await;
    let (asset, _, _sim) = simulated_asset(&on, 6, 5).await;
    let matched = pairs(&on, asset).await;
    let verified: Vec<_> = matched.iter().filter(|p| p.2).collect();
    assert!(
        verified.len() >= 4,
        "photos that verified nothing reached for their best by S: {matched:?}"
    );
    // The first photo had no earlier photo to retrieve; it is reached among the later ones.
    let first = matched.iter().map(|p| p.0.min(p.1)).min().unwrap();
    assert!(
        verified.iter().any(|p| p.0 == first || p.1 == first),
        "{matched:?}"
    );
    // Once every photo is placed, nothing more is asked: the reach does not repeat.
    let cfg = &on.service.state.app.config.matching;
    let placed: std::collections::HashSet<i64> = verified.iter().flat_map(|p| [p.0, p.1]).collect();
    let left = pending(&on, asset, cfg).await;
    assert!(
        left.iter().all(|(_, photo)| !placed.contains(photo)),
        "placed photos still reach: {left:?}"
    );
}

#[tokio::test]
async fn the_closure_stops_at_the_pair_budget() {
    // Retrieval: the previous photo only (11 pairs); the closure does the rest.
    let narrow = |c: &mut trestle::config::Config| {
        c.matching.retrieval.top_k = 0;
        c.matching.retrieval.zoom_top_k = 0;
        c.matching.retrieval.sequence_neighbours = 1;
    };
    let open = TestApp::start_with(|c| {
        narrow(c);
        c.matching.closure.max_pairs_per_photo = 1000;
    })
    .await;
    let (asset, _, _sim) = simulated_asset(&open, 12, 5).await;
    let unbounded = pairs(&open, asset).await.len();

    let per_photo = 1;
    let capped = TestApp::start_with(|c| {
        narrow(c);
        c.matching.closure.max_pairs_per_photo = per_photo;
    })
    .await;
    let (asset, _, _sim) = simulated_asset(&capped, 12, 5).await;
    let within = pairs(&capped, asset).await;
    assert!(
        unbounded > per_photo * 12,
        "the closure alone matches {unbounded} pairs, within the budget: the test shows nothing"
    );
    assert!(
        within.len() <= per_photo * 12,
        "{} pairs matched, budget {}",
        within.len(),
        per_photo * 12
    );
    // It stopped for the budget: unbounded, the closure would still ask for pairs.
    let mut uncapped = capped.service.state.app.config.matching.clone();
    uncapped.closure.max_pairs_per_photo = 1000;
    let left = pending(&capped, asset, &uncapped).await;
    let none_left = pending(&capped, asset, &capped.service.state.app.config.matching).await;
    assert!(
        !left.is_empty() && none_left.is_empty(),
        "left {left:?}, within budget {none_left:?}"
    );
}

#[tokio::test]
async fn pairs_already_queued_are_not_asked_again_and_count_against_the_budget() {
    // Matched up to its budget of one pair per photo, the asset still has closure candidates.
    let app = TestApp::start_with(|c| {
        c.matching.retrieval.top_k = 0;
        c.matching.retrieval.zoom_top_k = 0;
        c.matching.retrieval.sequence_neighbours = 1;
        c.matching.closure.max_pairs_per_photo = 1;
    })
    .await;
    let (asset, _, _sim) = simulated_asset(&app, 12, 5).await;
    let matched = pairs(&app, asset).await;
    assert_eq!(matched.len(), 12, "matched {matched:?}");
    // Room for 12 more pairs, more than the closure has candidates.
    let mut roomy = app.service.state.app.config.matching.clone();
    roomy.closure.max_pairs_per_photo = 2;
    let candidates = pending(&app, asset, &roomy).await;
    assert!(
        candidates.len() >= 6 && candidates.len() <= 12,
        "candidates {candidates:?}"
    );
    let norm = |(a, b): (i64, i64)| (a.min(b), a.max(b));
    let mut photos: Vec<i64> = matched.iter().flat_map(|p| [p.0, p.1]).collect();
    photos.sort_unstable();
    photos.dedup();
    let known: std::collections::HashSet<(i64, i64)> = matched
        .iter()
        .map(|p| norm((p.0, p.1)))
        .chain(candidates.iter().copied().map(norm))
        .collect();
    // Queued, not matched yet: one candidate, and four pairs the closure would never ask for.
    let first = *photos.first().unwrap();
    let others: Vec<i64> = photos
        .iter()
        .copied()
        .filter(|&o| o != first && !known.contains(&norm((first, o))))
        .take(4)
        .collect();
    assert_eq!(others.len(), 4, "photos {photos:?}");
    let (asked_c, asked_a) = candidates[0];
    let mut tx = app.service.state.app.db.write().await.unwrap();
    for (photo, with) in [(asked_c, vec![asked_a]), (first, others)] {
        let payload = serde_json::json!({ "pairs": with });
        enqueue(
            &app,
            &mut tx,
            trestle::jobs::TaskKind::MatchPairs,
            asset,
            Some(photo),
            payload,
        )
        .await;
    }
    let next = trestle::jobs::close_graph::pending_pairs(&mut tx, asset, &roomy)
        .await
        .unwrap();
    drop(tx);
    assert!(
        !next.iter().any(|&p| norm(p) == norm((asked_c, asked_a))),
        "a queued pair asked again: {next:?}"
    );
    // 12 matched + 5 queued of a budget of 24: room for 7.
    assert_eq!(
        next.len(),
        (candidates.len() - 1).min(7),
        "next {next:?} of candidates {candidates:?}"
    );
}

#[tokio::test]
async fn a_failed_pair_is_matched_again_once_predicted_and_a_last_time_on_the_quiet_asset() {
    let app = TestApp::start().await;
    let (asset, _, _sim) = simulated_asset(&app, 8, 5).await;
    let pool = app.service.state.app.db.sqlite();
    // A verified pair the closure would predict worth matching, were it not verified: through
    // a verified partner in common, homographies on both sides.
    let edges = trestle::jobs::close_graph::verified_edges(pool, asset)
        .await
        .unwrap();
    let sizes: std::collections::HashMap<i64, (u32, u32)> =
        trestle::store::images::for_asset(pool, asset)
            .await
            .unwrap()
            .iter()
            .map(|i| (i.id, trestle::store::images::oriented_size(i)))
            .collect();
    let rule = trestle::jobs::close_graph::closure_rule(&app.service.state.app.config.matching);
    let all: std::collections::HashSet<(i64, i64)> =
        edges.iter().map(|e| (e.a.min(e.b), e.a.max(e.b))).collect();
    let (a, b) = edges
        .iter()
        .filter(|e| e.h.is_some())
        .map(|e| (e.a.min(e.b), e.a.max(e.b)))
        .find(|&pair| {
            let others: Vec<_> = edges
                .iter()
                .filter(|e| (e.a.min(e.b), e.a.max(e.b)) != pair)
                .cloned()
                .collect();
            let retry = [pair].into();
            trestle::overlaps::closure::candidates(
                &others,
                &all,
                &retry,
                &sizes,
                &std::collections::HashMap::new(),
                rule,
            )
            .contains(&pair)
        })
        .expect("a verified pair that its partners predict");
    // Recorded as failed, as if matched before anything placed its photos.
    let fail = |predicted: i64| async move {
        sqlx::query(
            "UPDATE overlaps SET verified = 0, inliers = 0, model = NULL, homography = NULL, predicted = ?
             WHERE image_a = ? AND image_b = ?",
        )
        .bind(predicted)
        .bind(a)
        .bind(b)
        .execute(pool)
        .await
        .unwrap();
    };
    let cfg = app.service.state.app.config.matching.clone();
    let mut off = cfg.clone();
    off.closure.retry_predicted = false;
    // Failed under a prediction already: not asked again, until the asset is quiet and nothing
    // else is pending; then it has a last try (and after that, none).
    let last = |app: &TestApp, matching: trestle::config::MatchingConfig| {
        let db = app.service.state.app.db.clone();
        async move {
            let mut tx = db.write().await.unwrap();
            trestle::jobs::close_graph::last_tries(&mut tx, asset, &matching)
                .await
                .unwrap()
        }
    };
    fail(1).await;
    assert!(!pending(&app, asset, &cfg).await.contains(&(a, b)));
    assert!(last(&app, cfg.clone()).await.contains(&(a, b)));
    let mut no_last = cfg.clone();
    no_last.closure.last_tries = false;
    assert!(last(&app, no_last).await.is_empty());
    fail(2).await;
    assert!(!last(&app, cfg.clone()).await.contains(&(a, b)));
    assert!(!pending(&app, asset, &cfg).await.contains(&(a, b)));
    // Failed with none: asked again, now that the closure predicts it (unless turned off).
    fail(0).await;
    assert!(pending(&app, asset, &cfg).await.contains(&(a, b)));
    assert!(!pending(&app, asset, &off).await.contains(&(a, b)));
    // The close_graph task asks for it; matched again it verifies, and is not asked for again.
    let mut tx = app.service.state.app.db.write().await.unwrap();
    enqueue(
        &app,
        &mut tx,
        trestle::jobs::TaskKind::CloseGraph,
        asset,
        None,
        serde_json::json!({}),
    )
    .await;
    tx.commit().await.unwrap();
    app.wait_idle(asset).await;
    let (verified, predicted): (i64, i64) = sqlx::query_as(
        "SELECT verified, predicted FROM overlaps WHERE image_a = ? AND image_b = ?",
    )
    .bind(a)
    .bind(b)
    .fetch_one(pool)
    .await
    .unwrap();
    assert!(
        verified == 1 && predicted == 1,
        "verified {verified}, predicted {predicted}"
    );
    assert!(!pending(&app, asset, &cfg).await.contains(&(a, b)));
}

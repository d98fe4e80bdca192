//! COCO files as labelling tools export them (tests/fixtures/coco, made by make_fixtures.py from
//! the tools' documented formats) import as they are: CVAT's uncompressed RLE masks with
//! `iscrowd: 1` and `images/` prefixes, Label Studio's polygons, pycocotools' own compressed RLE
//! and a two-part polygon. The export gives back the same masks, pixel for pixel, read by our
//! decoder and, where `scripts/bootstrap --test` installed it, by pycocotools.

use crate::common;

use std::collections::BTreeMap;
use std::process::Command;

use axum::http::StatusCode;
use common::*;
use serde_json::{json, Value};
use trestle_core::coco::{CocoFile, Mask};

const FIXTURES: [&str; 3] = [
    "cvat-coco-1.0",
    "label-studio-coco",
    "pycocotools-roundtrip",
];

fn fixture(name: &str) -> Value {
    let path = repo().join(format!("tests/fixtures/coco/{name}.json"));
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// An asset with a `detection: external` survey holding p1.jpg and p2.jpg (64×48).
async fn survey_with_photos(app: &TestApp) -> (i64, i64) {
    let asset = app.new_asset("labelled").await;
    let survey = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": "labelled", "captured_on": "2026-05-01", "source": "manual", "detection": "external"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let (p1, p2) = (jpeg(64, 48, 1), jpeg(64, 48, 2));
    let up = app
        .upload(survey, &[("p1.jpg", &p1), ("p2.jpg", &p2)])
        .await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    (asset, survey)
}

/// Per photo, its masks as compressed RLE strings, sorted.
fn masks_by_photo(coco: &CocoFile) -> BTreeMap<String, Vec<String>> {
    let mut out: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for image in &coco.images {
        let base = image.file_name.rsplit('/').next().unwrap().to_string();
        let mut masks: Vec<String> = coco
            .annotations
            .iter()
            .filter(|a| a.image_id == image.id)
            .map(|a| {
                Mask::from_segmentation(&a.segmentation, image.width, image.height)
                    .unwrap()
                    .to_rle()
            })
            .collect();
        masks.sort();
        out.entry(base).or_default().extend(masks);
    }
    out
}

#[tokio::test]
async fn labelling_tool_exports_import_as_they_are_and_come_back_pixel_for_pixel() {
    let expected: Value = serde_json::from_slice(
        &std::fs::read(repo().join("tests/fixtures/coco/expected.json")).unwrap(),
    )
    .unwrap();
    let python = repo().join(".deps/coco/bin/python");
    for name in FIXTURES {
        let app = TestApp::start().await;
        let (asset, survey) = survey_with_photos(&app).await;
        let file = fixture(name);
        let r = app
            .post(&format!("/v1/surveys/{survey}/detections"), file.clone())
            .await;
        assert_eq!(r.status, StatusCode::ACCEPTED, "{name}: {:?}", r.json());
        let answer = r.json();
        let annotations = file["annotations"].as_array().unwrap().len();
        assert_eq!(answer["detections"], annotations, "{name}: {answer}");
        assert_eq!(answer["unmatched_file_names"], json!([]), "{name}");
        assert_eq!(answer["ambiguous_file_names"], json!([]), "{name}");
        app.wait_idle(asset).await;

        let export = app.get(&format!("/v1/assets/{asset}/export")).await;
        assert_eq!(export.status, StatusCode::OK);
        let exported: CocoFile = serde_json::from_slice(&export.body).unwrap();
        // The masks pycocotools decodes from the fixture, as our decoder reads the export.
        let want: BTreeMap<String, Vec<String>> =
            serde_json::from_value(expected[name].clone()).unwrap();
        let mut got = masks_by_photo(&exported);
        got.retain(|photo, _| want.contains_key(photo));
        assert_eq!(got, want, "{name}: the export's masks differ");
        // iscrowd comes back as it went in.
        let crowd_in = file["annotations"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|a| a["iscrowd"] == 1)
            .count();
        let crowd_out = exported
            .annotations
            .iter()
            .filter(|a| a.iscrowd == 1)
            .count();
        assert_eq!(crowd_in, crowd_out, "{name}");
        let listed = app
            .get(&format!("/v1/images/{}/detections", exported.images[0].id))
            .await
            .json();
        assert!(listed["items"]
            .as_array()
            .unwrap()
            .iter()
            .all(|d| d["crowd"].is_boolean()));

        // The same export through pycocotools.
        if python.exists() {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("export.json");
            std::fs::write(&path, &export.body).unwrap();
            let out = Command::new(&python)
                .arg(repo().join("tests/fixtures/coco/check_export.py"))
                .arg(&path)
                .arg(repo().join(format!("tests/fixtures/coco/{name}.json")))
                .output()
                .unwrap();
            assert!(
                out.status.success(),
                "{name}: pycocotools reads other masks: {}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        } else {
            eprintln!(
                "{name}: pycocotools check skipped: {} is absent (scripts/bootstrap --test installs it)",
                python.display()
            );
        }
    }
}

#[tokio::test]
async fn a_crowd_mask_from_cvat_is_matched_like_any_other() {
    // CVAT marks every mask `iscrowd: 1`: such a crack must still chain across photos.
    let sim = simulated_flight(8, 3).await;
    let mut truth: Value =
        serde_json::from_slice(&std::fs::read(sim.path().join("truth.json")).unwrap()).unwrap();
    for a in truth["annotations"].as_array_mut().unwrap() {
        a["iscrowd"] = json!(1);
    }
    std::fs::write(sim.path().join("truth.json"), truth.to_string()).unwrap();
    let app = TestApp::start().await;
    let asset = app.new_asset("crowd").await;
    let names: Vec<String> = truth["images"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i["file_name"].as_str().unwrap().to_string())
        .collect();
    external_survey(&app, asset, sim.path(), &names, "2026-05-01").await;
    let chains = app
        .get(&format!("/v1/assets/{asset}/chains?min_size=2"))
        .await
        .json();
    assert!(
        chains["total"].as_i64().unwrap() > 0,
        "no chain from crowd masks: {chains}"
    );
}

#[tokio::test]
async fn names_that_match_no_photo_or_several_are_reported_and_bad_masks_change_nothing() {
    let app = TestApp::start().await;
    let (asset, survey) = survey_with_photos(&app).await;
    // A second p1.jpg (other bytes) in the same survey: a name two photos answer to.
    let other = jpeg(64, 48, 3);
    let up = app.upload(survey, &[("p1.jpg", &other)]).await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    let mut file = fixture("cvat-coco-1.0");
    file["images"]
        .as_array_mut()
        .unwrap()
        .push(json!({"id": 9, "width": 64, "height": 48, "file_name": "images/p9.jpg"}));
    let r = app
        .post(&format!("/v1/surveys/{survey}/detections"), file.clone())
        .await;
    assert_eq!(r.status, StatusCode::ACCEPTED, "{:?}", r.json());
    let answer = r.json();
    assert_eq!(answer["ambiguous_file_names"], json!(["images/p1.jpg"]));
    assert_eq!(answer["unmatched_file_names"], json!(["images/p9.jpg"]));
    // Only p2.jpg's one annotation was imported.
    assert_eq!(answer["detections"], 1, "{answer}");
    assert_eq!(answer["images_updated"], 1, "{answer}");

    // Runs that do not cover the photo: 422 invalid_mask, and p2.jpg keeps its detection.
    let images = app
        .get(&format!("/v1/surveys/{survey}/images"))
        .await
        .json();
    let p2 = images["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|i| i["file_name"] == "p2.jpg")
        .unwrap()["id"]
        .as_i64()
        .unwrap();
    let before = app.get(&format!("/v1/images/{p2}/detections")).await.json();
    assert_eq!(before["items"].as_array().unwrap().len(), 1);
    let mut short = fixture("cvat-coco-1.0");
    let counts = short["annotations"][2]["segmentation"]["counts"]
        .as_array_mut()
        .unwrap();
    let last = counts.pop().unwrap().as_u64().unwrap();
    counts.push(json!(last - 1));
    let r = app
        .post(&format!("/v1/surveys/{survey}/detections"), short)
        .await;
    assert_eq!(r.status, StatusCode::UNPROCESSABLE_ENTITY, "{:?}", r.json());
    assert_eq!(r.code(), "invalid_mask");
    assert!(r.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("runs cover"));
    // iscrowd other than 0 or 1: 400.
    let mut two = fixture("cvat-coco-1.0");
    two["annotations"][2]["iscrowd"] = json!(2);
    let r = app
        .post(&format!("/v1/surveys/{survey}/detections"), two)
        .await;
    assert_eq!(r.status, StatusCode::BAD_REQUEST, "{:?}", r.json());
    let after = app.get(&format!("/v1/images/{p2}/detections")).await.json();
    assert_eq!(
        after["items"], before["items"],
        "a refused import changed p2.jpg"
    );
    app.wait_idle(asset).await;
}

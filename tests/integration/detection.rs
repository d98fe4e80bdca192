//! The bundled crack model on real photos (../shared/data; skipped with a message without it):
//! the Rust pre- and post-processing reproduce the model card's scores, and a photo uploaded
//! to a `detection: model` survey comes back with crack detections that lie on its cracks.

use crate::common;

use std::path::PathBuf;

use axum::http::{Method, StatusCode};
use common::*;
use trestle_lab::bench::detection::{score_set, ExportScores};
use trestle_lab::bench::labels::read_label;
use trestle_lab::eval::{CrackCounts, PixelTally};
use trestle_vision::detect::Tiling;
use trestle_vision::runtime::LoadOptions;

fn data() -> Option<PathBuf> {
    let dir = repo().join("../shared/data");
    if dir.join("uav75/val_img").is_dir() {
        Some(dir)
    } else {
        eprintln!("skipping: ../shared/data/uav75 is absent");
        None
    }
}

/// Uploads one photo to a new survey, waits for its tasks and returns its image id and the
/// answer of `GET /v1/images/{id}/detections`.
fn export() -> ExportScores {
    serde_json::from_slice(&std::fs::read(repo().join("models/crack-seg.scores.json")).unwrap())
        .unwrap()
}

/// The bundled crack model: with `full_precision` (the default configuration) the fp32 export,
/// without it the INT8 file made from it.
fn segmenter(full_precision: bool) -> std::sync::Arc<trestle_vision::detect::Segmenter> {
    let runtime = trestle_vision::runtime::load(
        &repo().join("models"),
        &repo().join(".deps/onnxruntime/libonnxruntime.so.1.31.1"),
        LoadOptions {
            full_precision,
            ..LoadOptions::one_cpu_session()
        },
    );
    assert!(runtime.ready(), "{:?}", runtime.models);
    runtime.segmenters[0].clone()
}

#[test]
fn the_rust_path_reproduces_the_model_card_on_uav75() {
    let Some(data) = data() else { return };
    let export = export();
    let files = &export.test_files["uav75"];
    let segmenter = segmenter(false);
    let python = &export
        .test_of(&segmenter.version)
        .expect("crack-seg.scores.json scores the INT8 model")["uav75"];
    let tiling = tiling(64, false);
    let (rust, _, _) = score_set(&segmenter, &data, files, "crack", tiling).unwrap();
    // Same tiles, same blending, same threshold: only float rounding may differ.
    assert!(
        (rust.iou - python.iou).abs() < 0.005,
        "{rust:?} vs {python:?}"
    );
    assert!(
        (rust.f1_2px - python.f1_2px).abs() < 0.005,
        "{rust:?} vs {python:?}"
    );
    // And the model is of some use: most true crack pixels are found within 2 px.
    assert!(rust.recall_2px > 0.5, "{rust:?}");
}

/// The bundled INT8 crack model is the quantization of the fp32 export (its `reference_file` in
/// models.toml, run with `detection.full_precision`, the default). On real photos the two must draw the same
/// cracks: pixel for pixel on uav75's longest test crack, and by the scores on every uav75 test
/// photo.
#[test]
fn the_quantized_crack_model_agrees_with_its_fp32_reference_on_real_photos() {
    let Some(data) = data() else { return };
    let export = export();
    let shipped = segmenter(false);
    let reference = segmenter(true);
    assert_ne!(
        shipped.version, reference.version,
        "models.toml names no full-precision reference for the crack model"
    );
    assert!(
        reference.version == export.sha256[..12],
        "the reference is the scored fp32 export"
    );
    let tiling = tiling(64, false);
    let photo =
        trestle_vision::detect::read_upright(&data.join("uav75/val_img/DSC00551.jpg")).unwrap();
    let threshold = shipped.reported[0].threshold;
    let [q, f] = [&shipped, &reference].map(|s| {
        s.probabilities(&photo, tiling).unwrap().maps[0]
            .iter()
            .map(|&p| p >= threshold)
            .collect::<Vec<_>>()
    });
    let both = q.iter().zip(&f).filter(|(a, b)| **a && **b).count();
    let either = q.iter().zip(&f).filter(|(a, b)| **a || **b).count();
    assert!(
        either > 1000,
        "fp32 draws the crack of DSC00551: {either} px"
    );
    let agreement = both as f64 / either as f64;
    assert!(
        agreement > 0.8,
        "INT8 and fp32 masks overlap at IoU {agreement:.3}"
    );

    let files = &export.test_files["uav75"];
    let (int8, _, _) = score_set(&shipped, &data, files, "crack", tiling).unwrap();
    let (fp32, _, _) = score_set(&reference, &data, files, "crack", tiling).unwrap();
    assert!(
        int8.f1_2px > fp32.f1_2px - 0.02 && int8.recall_2px > fp32.recall_2px - 0.03,
        "INT8 {int8:?} against fp32 {fp32:?}"
    );
}

#[tokio::test]
async fn a_photo_of_a_cracked_bridge_gets_crack_detections_on_its_cracks() {
    let Some(data) = data() else { return };
    let export = export();
    let [image, label] = &export.test_files["uav75"].pairs[0];
    let photo = std::fs::read(data.join(image)).unwrap();
    let app = TestApp::start().await;
    let (_, list) = detections_of(&app, "DSC.jpg", &photo).await;

    let models = app.get("/v1/models").await.json();
    let crack = models["classes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["class"] == "crack")
        .unwrap();
    let version = crack["model"].as_str().expect("a model detects cracks");
    let corrosion = models["classes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["class"] == "corrosion")
        .unwrap();
    assert!(corrosion["model"].is_null(), "{models}");
    assert!(corrosion["note"]
        .as_str()
        .unwrap()
        .contains("no bundled model"));

    let items = list["items"].as_array().unwrap();
    assert!(!items.is_empty(), "no detections on a cracked photo");
    let (w, h, truth) = read_label(&data.join(label), &export.test_files["uav75"].crack).unwrap();
    let mut predicted = vec![0u8; truth.len()];
    for d in items {
        assert_eq!(d["class"], "crack");
        assert_eq!(d["source"], "model");
        assert_eq!(d["model"], version);
        let score = d["score"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&score));
        assert!(d["length_px"].as_f64().unwrap() >= 1.0);
        assert!(d["max_width_px"].as_f64().unwrap() >= 1.0);
        assert!(d["mm_per_px"].is_null() && d["length_mm"].is_null());
        let polygon = &d["polygons"][0];
        assert!(polygon.as_array().unwrap().len() >= 6, "{d}");
        let size = [h, w];
        assert_eq!(d["segmentation"]["size"], serde_json::json!(size));
        let mask =
            trestle_core::coco::Mask::from_rle(size, d["segmentation"]["counts"].as_str().unwrap())
                .unwrap();
        assert_eq!(mask.area() as i64, d["area"].as_i64().unwrap());
        for (p, m) in predicted.iter_mut().zip(&mask.data) {
            *p |= *m;
        }
    }
    // The stored masks, drawn over the photo, follow its labelled cracks.
    let mut tally = PixelTally::default();
    tally.add(&predicted, &truth, w as usize);
    let s = tally.scores();
    assert!(s.precision_2px > 0.5 && s.recall_2px > 0.5, "{s:?}");
}

/// `detection.execution_provider = "cuda"` where the ONNX Runtime library has no CUDA provider
/// (the PyPI CPU wheel `scripts/bootstrap` installs): the service starts, says in `/readyz` that
/// the CPU runs the models and why, and detects as before.
#[tokio::test]
async fn a_cuda_setting_without_its_provider_runs_on_the_cpu_and_says_so() {
    let Some(data) = data() else { return };
    let export = export();
    let [image, _] = &export.test_files["uav75"].pairs[0];
    let photo = std::fs::read(data.join(image)).unwrap();
    let app = TestApp::start_with(|c| {
        c.detection.execution_provider = trestle::config::ExecutionProvider::Cuda;
    })
    .await;
    let ready = app.call(Method::GET, "/readyz", None, None).await;
    assert_eq!(ready.status, StatusCode::OK, "{:?}", ready.json());
    let body = ready.json();
    if body["execution_provider"] == "cuda" {
        eprintln!("this ONNX Runtime has a CUDA provider: nothing falls back here");
        return;
    }
    assert_eq!(body["execution_provider"], "cpu", "{body}");
    let why = body["execution_provider_fallback"].as_str().unwrap();
    assert!(why.contains("CUDA"), "{why}");
    let (_, list) = detections_of(&app, "DSC.jpg", &photo).await;
    assert!(!list["items"].as_array().unwrap().is_empty());
}

/// uav75's DSC00551 (a validation photo, never trained on): one long crack across the photo
/// with a branch, that the model's probability map breaks into pieces. Uploaded, it comes back
/// as one detection on that crack; with the manifest's joining and hysteresis turned off, the
/// same map gives several.
#[tokio::test]
async fn one_long_crack_on_a_real_photo_is_one_detection() {
    let Some(data) = data() else { return };
    let image = data.join("uav75/val_img/DSC00551.jpg");
    let label = data.join("uav75/val_lab/DSC00551.png");
    let (w, h, truth) = read_label(&label, "red==255").unwrap();
    let on_the_crack = |boxes: &[([u32; 4], &[u8])]| {
        let mut c = CrackCounts::default();
        c.add(&truth, w as usize, boxes);
        c
    };

    // The pieces the model's map falls into at one threshold, without joining.
    let segmenter = segmenter(true);
    let bgr = trestle_vision::detect::read_upright(&image).unwrap();
    let p = segmenter.probabilities(&bgr, tiling(64, false)).unwrap();
    let mut plain = segmenter.reported.clone();
    for r in &mut plain {
        r.continue_threshold = None;
        r.join_gap = None;
    }
    let pieces = trestle_vision::detect::found_in(&p, &plain, segmenter.min_area).unwrap();
    let boxes: Vec<([u32; 4], &[u8])> =
        pieces.iter().map(|f| (f.bbox, f.crop.as_slice())).collect();
    let before = on_the_crack(&boxes);
    assert_eq!(before.labelled, 1, "{before:?}");
    assert!(before.pieces >= 3, "the map alone is in pieces: {before:?}");

    // Through the service, with the manifest's settings.
    let app = TestApp::start().await;
    let photo = std::fs::read(&image).unwrap();
    let (image_id, list) = detections_of(&app, "DSC00551.jpg", &photo).await;
    let masks: Vec<trestle_core::coco::Mask> = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["class"] == "crack")
        .map(|d| {
            trestle_core::coco::Mask::from_rle(
                [h, w],
                d["segmentation"]["counts"].as_str().unwrap(),
            )
            .unwrap()
        })
        .collect();
    // What a person sees: the overlay, kept for reading by eye.
    let overlay = app.get(&format!("/v1/images/{image_id}/overlay.png")).await;
    assert_eq!(overlay.status, StatusCode::OK);
    let artifacts = repo().join("target/test-artifacts");
    std::fs::create_dir_all(&artifacts).unwrap();
    std::fs::write(artifacts.join("DSC00551-overlay.png"), &overlay.body).unwrap();
    // The same detections drawn without the photo (whose licence keeps it out of the repo):
    // the label in grey, the overlay's numbers and legend on top. docs/pictures holds a copy.
    let blank = image::RgbImage::from_fn(w, h, |x, y| {
        if truth[(y * w + x) as usize] != 0 {
            image::Rgb([170, 170, 170])
        } else {
            image::Rgb([255, 255, 255])
        }
    });
    let blank_path = artifacts.join("DSC00551-label.png");
    blank.save(&blank_path).unwrap();
    let drawn: Vec<trestle::render::Drawn> = list["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["class"] == "crack")
        .zip(&masks)
        .map(|(d, m)| trestle::render::Drawn {
            class: "crack".into(),
            mask: m.clone(),
            label: format!("crack {:.2}", d["score"].as_f64().unwrap_or(0.0)),
        })
        .collect();
    let canvas = trestle::render::photo(&blank_path, None, u64::MAX).unwrap();
    let picture = trestle::render::overlay(&canvas, &drawn, None).unwrap();
    std::fs::write(
        artifacts.join("DSC00551-detections.png"),
        trestle::render::encode(&picture, trestle::render::Encoding::Png).unwrap(),
    )
    .unwrap();
    let whole: Vec<([u32; 4], &[u8])> = masks
        .iter()
        .map(|m| ([0, 0, w, h], m.data.as_slice()))
        .collect();
    let after = on_the_crack(&whole);
    let pieces_after = after.pieces;
    std::fs::write(
        artifacts.join("DSC00551-pieces.txt"),
        format!("{before:?}\n{after:?}\n"),
    )
    .unwrap();
    assert_eq!(
        (after.found, pieces_after),
        (1, 1),
        "the long crack is one detection (before joining: {} pieces): {after:?}",
        before.pieces
    );
    assert_eq!(after.merged, 0, "{after:?}");
}

/// A photo with a red bar, 1200×900 (larger than the instance model's 800 px, so it is scaled).
fn red_bar_png() -> Vec<u8> {
    let img = image::RgbImage::from_fn(1200, 900, |x, y| {
        if (300..700).contains(&x) && (200..260).contains(&y) {
            image::Rgb([230, 20, 20])
        } else {
            let v = (90 + (x * 7 + y * 13) % 40) as u8;
            image::Rgb([v, v, v])
        }
    });
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A models folder holding only the Mask R-CNN-convention fixture (tests/fixtures).
fn instance_models(dir: &std::path::Path) {
    let onnx = repo().join("tests/fixtures/instance-red.onnx");
    let bytes = std::fs::read(&onnx).unwrap();
    std::fs::write(dir.join("instance-red.onnx"), &bytes).unwrap();
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(&bytes))
    };
    std::fs::write(
        dir.join("models.toml"),
        format!(
            "[[model]]\nname = \"red-things\"\nfile = \"instance-red.onnx\"\ntask = \"instance\"\n\
             sha256 = \"{sha}\"\ninput_size = [800, 800]\nclasses = [\"background\", \"ruler\", \"crack\"]\n"
        ),
    )
    .unwrap();
}

#[tokio::test]
async fn an_instance_model_is_registered_in_the_manifest_without_code_changes() {
    let models = tempfile::tempdir().unwrap();
    instance_models(models.path());
    let dir = models.path().to_path_buf();
    let app = TestApp::start_with(|c| c.models.dir = dir).await;
    let (_, list) = detections_of(&app, "bar.png", &red_bar_png()).await;
    let items = list["items"].as_array().unwrap();
    // Label 1 is a ruler at 0.9; label 2 (a crack at 0.2) is under its 0.5 threshold.
    assert_eq!(items.len(), 1, "{list}");
    let d = &items[0];
    assert_eq!(d["class"], "ruler");
    assert!((d["score"].as_f64().unwrap() - 0.9).abs() < 1e-6);
    assert!(d["model"].as_str().unwrap().starts_with("red-things@"));
    let bbox: Vec<i64> = d["bbox"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    let expected = [300, 200, 400, 60];
    for (got, want) in bbox.iter().zip(expected) {
        assert!((got - want).abs() <= 3, "{bbox:?} vs {expected:?}");
    }
    assert_eq!(d["segmentation"]["size"], serde_json::json!([900, 1200]));
    let models = app.get("/v1/models").await.json();
    let ruler = models["classes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["class"] == "ruler")
        .unwrap();
    assert!(ruler["model"].as_str().unwrap().starts_with("red-things@"));
}

/// `trestle-lab bench --detection model` end to end on a small wall of held-out real cracks
/// (models/crack-seg.test-sources.json, uav75's val photos and CrackForest's test photos): the
/// bundled models detect, nothing of the truth is imported, and the report scores the models'
/// detections against the truth. With the truth imported instead, the same survey's
/// detections score exactly 1.
#[test]
fn the_bench_scores_the_models_own_detections_on_real_cracks() {
    let Some(data) = data() else { return };
    let sim = tempfile::tempdir().unwrap();
    trestle_lab::simulate::run(&trestle_lab::simulate::Options {
        mode: trestle_lab::simulate::Mode::Uav,
        out: sim.path().to_path_buf(),
        photos: 6,
        seed: 3,
        width: 1024,
        height: 768,
        forward_overlap: 0.7,
        side_overlap: 0.6,
        years: 1,
        min_overlap: 0.15,
        source: vec![repo().join("models/crack-seg.test-sources.json")],
        source_root: data,
        source_mm_per_px: 1.0,
        layout: trestle_lab::simulate::Layout::Grid,
        passes: 1,
    })
    .unwrap();
    let work = tempfile::tempdir().unwrap();
    let run = |detection| {
        let options = trestle_lab::bench::BenchOptions {
            input: sim.path().to_path_buf(),
            work: work.path().to_path_buf(),
            variants: vec![("retrieval".into(), test_config(work.path()))],
            detection,
            runs: 1,
            colmap: None,
            load: trestle_lab::bench::load::LoadOptions {
                seconds: 1,
                connections: 1,
            },
            shared: Default::default(),
        };
        tokio::runtime::Runtime::new()
            .unwrap()
            .block_on(trestle_lab::bench::run(&options))
            .unwrap()
    };
    let model = run(trestle_lab::bench::Detections::Model);
    let crack = &model.variants[0].report.detection["crack"];
    assert!(
        crack.iou > 0.05 && crack.iou < 0.95,
        "the models' own cracks, scored against the truth: {crack:?}"
    );
    assert!(crack.instances.precision > 0.3, "{crack:?}");
    assert!(model.markdown().contains("## Detections against the truth"));
    let truth = run(trestle_lab::bench::Detections::Truth);
    let crack = &truth.variants[0].report.detection["crack"];
    assert!((crack.iou - 1.0).abs() < 1e-9, "{crack:?}");
}

/// A models folder holding the semantic fixture (tests/fixtures/semantic-red.onnx: red pixels
/// are `thing`), its manifest entry ending with `extra` (scale keys), loaded; the caller checks
/// whether it is ready.
fn semantic_red(dir: &std::path::Path, extra: &str) -> trestle_vision::runtime::RuntimeStatus {
    let bytes = std::fs::read(repo().join("tests/fixtures/semantic-red.onnx")).unwrap();
    std::fs::write(dir.join("semantic-red.onnx"), &bytes).unwrap();
    let sha = {
        use sha2::Digest;
        hex::encode(sha2::Sha256::digest(&bytes))
    };
    std::fs::write(
        dir.join("models.toml"),
        format!(
            "[[model]]\nname = \"red\"\nfile = \"semantic-red.onnx\"\ntask = \"semantic\"\n\
             sha256 = \"{sha}\"\ninput_size = [128, 128]\nclasses = [\"background\", \"thing\"]\n{extra}"
        ),
    )
    .unwrap();
    trestle_vision::runtime::load(
        dir,
        &repo().join(".deps/onnxruntime/libonnxruntime.so.1.31.1"),
        LoadOptions::one_cpu_session(),
    )
}

/// Tiles of the model's own size, overlapping by `overlap`.
fn tiling(overlap: u32, full_resolution: bool) -> Tiling {
    Tiling {
        tile: 0,
        overlap,
        full_resolution,
    }
}

/// A 1200×900 grey photo with a red bar 400×60 at (300, 200) and a red line 600×2 from
/// (300, `line_y`), read as the detect task reads it.
fn bar_and_line(line_y: u32) -> opencv::core::Mat {
    let img = image::RgbImage::from_fn(1200, 900, |x, y| {
        let bar = (300..700).contains(&x) && (200..260).contains(&y);
        let line = (300..900).contains(&x) && (line_y..line_y + 2).contains(&y);
        if bar || line {
            image::Rgb([230, 20, 20])
        } else {
            let v = (90 + (x * 7 + y * 13) % 40) as u8;
            image::Rgb([v, v, v])
        }
    });
    let dir = tempfile::tempdir().unwrap();
    let photo = dir.path().join("bar.png");
    img.save(&photo).unwrap();
    trestle_vision::detect::read_upright(&photo).unwrap()
}

#[test]
fn a_model_with_a_max_side_runs_on_the_photo_scaled_down_and_answers_at_full_size() {
    // Scaled down to 300 on the long side the line is averaged into the grey around it; the bar
    // is still red.
    let bgr = bar_and_line(600);
    let tiling = tiling(32, false);
    let boxes = |max_side: Option<u32>| {
        let models = tempfile::tempdir().unwrap();
        let side = max_side.map_or(String::new(), |s| format!("max_side = {s}\n"));
        let runtime = semantic_red(models.path(), &side);
        assert!(runtime.ready(), "{:?}", runtime.models);
        let s = &runtime.segmenters[0];
        assert_eq!(s.max_side, max_side);
        let (size, found) = s.detect_image(&bgr, tiling).unwrap();
        assert_eq!(size, (1200, 900));
        let mut boxes: Vec<[u32; 4]> = found.iter().map(|f| f.bbox).collect();
        boxes.sort_unstable();
        boxes
    };
    let near = |got: [u32; 4], want: [u32; 4], px: i64| {
        got.iter()
            .zip(want)
            .all(|(g, w)| (i64::from(*g) - i64::from(w)).abs() <= px)
    };
    let native = boxes(None);
    assert_eq!(native.len(), 2, "{native:?}");
    assert!(near(native[0], [300, 200, 400, 60], 1), "{native:?}");
    assert!(near(native[1], [300, 600, 600, 2], 1), "{native:?}");
    let reduced = boxes(Some(300));
    assert_eq!(
        reduced.len(),
        1,
        "the line should be gone at 300 px: {reduced:?}"
    );
    // In the photo's own pixels, within a pixel of the reduced scale (4 px).
    assert!(near(reduced[0], [300, 200, 400, 60], 4), "{reduced:?}");
}

#[test]
fn a_coarse_to_fine_gate_runs_full_resolution_only_where_the_coarse_pass_sees_something() {
    // The bar of the test above is red at a quarter scale too, so its tiles run at full
    // resolution and it comes back exact; the 2 px line (split between two rows of 4×4 blocks)
    // is not red at a quarter scale, so no tile of it runs and it is not found.
    // `full_resolution` runs every tile again.
    let bgr = bar_and_line(603);
    let models = tempfile::tempdir().unwrap();
    let runtime = semantic_red(
        models.path(),
        "coarse_scale = 0.25\ncoarse_threshold = 0.5\n",
    );
    assert!(runtime.ready(), "{:?}", runtime.models);
    let s = &runtime.segmenters[0];
    let gate = s.gate.expect("the manifest's gate");
    assert_eq!(gate.scale, 0.25);
    let tiling = |full_resolution| tiling(32, full_resolution);
    let (_, run, all) = s.probabilities_gated(&bgr, tiling(false), gate).unwrap();
    assert!(run > 0 && run * 3 < all, "{run} of {all} tiles run");
    let boxes = |full_resolution| {
        let (_, found) = s.detect_image(&bgr, tiling(full_resolution)).unwrap();
        let mut boxes: Vec<[u32; 4]> = found.iter().map(|f| f.bbox).collect();
        boxes.sort_unstable();
        boxes
    };
    let gated = boxes(false);
    assert_eq!(gated.len(), 1, "{gated:?}");
    assert_eq!(gated[0], [300, 200, 400, 60]);
    let full = boxes(true);
    assert_eq!(full.len(), 2, "{full:?}");
    assert_eq!(full[1], [300, 603, 600, 2]);
}

#[test]
fn a_gate_with_a_max_side_runs_both_passes_on_the_scaled_photo() {
    // Scaled to 600 px the photo is 600×450; the gate's coarse pass is of that at half scale
    // (300 px), where the bar is red and the 2 px line is gone. So only the bar's tiles of the
    // 600 px photo run, and the bar comes back in the photo's own pixels.
    let bgr = bar_and_line(600);
    let tiling = tiling(32, false);
    let models = tempfile::tempdir().unwrap();
    let runtime = semantic_red(
        models.path(),
        "max_side = 600\ncoarse_scale = 0.5\ncoarse_threshold = 0.5\n",
    );
    assert!(runtime.ready(), "{:?}", runtime.models);
    let s = &runtime.segmenters[0];
    let (gated, run, all) = s.scaled(&bgr, tiling, s.max_side, s.gate).unwrap();
    assert_eq!((gated.width, gated.height), (1200, 900));
    assert!(
        run > 0 && run * 2 < all,
        "{run} of {all} tiles of the 600 px photo run"
    );
    let (ungated, run_all, _) = s.scaled(&bgr, tiling, s.max_side, None).unwrap();
    assert_eq!(run_all, all);
    let bar_of = |p: &trestle_vision::detect::Probabilities| {
        let mut boxes: Vec<[u32; 4]> = s.instances(p).unwrap().iter().map(|f| f.bbox).collect();
        boxes.sort_unstable();
        boxes
    };
    let (gated, ungated) = (bar_of(&gated), bar_of(&ungated));
    assert_eq!(ungated.len(), 2, "the line is found at 600 px: {ungated:?}");
    assert_eq!(gated.len(), 1, "{gated:?}");
    assert_eq!(gated[0], ungated[0]);
    let (_, found) = s.detect_image(&bgr, tiling).unwrap();
    assert_eq!(found.iter().map(|f| f.bbox).collect::<Vec<_>>(), gated);
}

#[test]
fn a_manifest_with_a_half_set_gate_or_half_a_reference_is_refused() {
    for extra in [
        "coarse_scale = 0.25\n",
        "coarse_threshold = 0.5\n",
        "coarse_scale = 1.5\ncoarse_threshold = 0.5\n",
        "max_side = 8\n",
        "reference_file = \"semantic-red.onnx\"\n",
        "reference_sha256 = \"00\"\n",
    ] {
        let models = tempfile::tempdir().unwrap();
        let runtime = semantic_red(models.path(), extra);
        assert!(!runtime.ready(), "{extra:?} was accepted");
        let error = runtime.models[0].error.clone().unwrap_or_default();
        assert!(error.contains("red:"), "{extra:?}: {error}");
    }
}

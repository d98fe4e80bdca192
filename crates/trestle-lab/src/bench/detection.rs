//! `trestle-lab bench-detection`: the bundled crack model through the service's own Rust path
//! (tiling, blending, thresholds, regions). It recomputes the model card's test scores on the
//! same test files the Python export scored (listed in `models/crack-seg.scores.json`), and
//! times one 512×512 tile and one 12 MP photo (median of several runs), with the peak memory.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::labels::{read_label, union_of};
use crate::eval::{CrackCounts, PixelScores, PixelTally};
use crate::simulate::source::ListedSet;
use trestle_vision::detect::{read_upright, Segmenter, Tiling};

pub struct DetectionBenchOptions {
    /// The real data root (../shared/data); the test files are relative to it.
    pub data: PathBuf,
    pub models: PathBuf,
    pub onnxruntime: PathBuf,
    /// The Python export's scores and test file list.
    pub scores: PathBuf,
    pub tiling: Tiling,
    pub tile_runs: usize,
    pub photo_runs: usize,
    /// Where the 12 MP test photo is written.
    pub work: PathBuf,
    /// The ruler model's rendered test set (written by export_ruler.py), if scored.
    pub rulers: Option<PathBuf>,
    /// The ruler export's scores.
    pub ruler_scores: PathBuf,
    /// The long sides the ruler model is scored at (None: native scale), one row each; empty:
    /// the manifest's own `max_side`.
    pub ruler_max_sides: Vec<Option<u32>>,
    /// `detection.execution_provider` and `detection.full_precision`, one session.
    pub load: trestle_vision::runtime::LoadOptions,
    /// The export's test sets scored (empty: all).
    pub sets: Vec<String>,
}

/// The ruler model on its rendered test set, through the Rust path.
#[derive(Debug, Serialize)]
pub struct RulerResult {
    pub model: String,
    pub version: String,
    /// The long side photos were scaled down to before tiling (None: native scale).
    pub max_side: Option<u32>,
    pub images: usize,
    pub rulers: usize,
    pub iou: f64,
    pub ap50: f64,
    /// The export's figures, for comparison.
    pub python_iou: Option<f64>,
    pub python_ap50: Option<f64>,
    /// Photos whose scale was read from their detected rulers, and the median relative error
    /// of those readings against the rendered scale.
    pub scale_read: usize,
    pub scale_median_error: Option<f64>,
    pub scale_within_5pct: usize,
    /// Rulers matched by a detection at IoU 0.5 or more (each truth once, best first).
    pub recalled: usize,
    pub tile_ms_median: f64,
}

/// What `export_crack.py` wrote: the model card's figures and the files they came from.
#[derive(Debug, Deserialize)]
pub struct ExportScores {
    pub model: String,
    pub sha256: String,
    pub threshold: f32,
    pub test: std::collections::BTreeMap<String, PixelScores>,
    pub test_files: std::collections::BTreeMap<String, ListedSet>,
    /// What `quantize_crack.py --test` wrote: the quantized model and its test scores.
    #[serde(default)]
    pub int8: Option<QuantizedScores>,
}

/// The `int8` section of the scores: the quantized model's file and both models' test scores
/// through ONNX Runtime, measured one after the other.
#[derive(Debug, Deserialize)]
pub struct QuantizedScores {
    pub model: String,
    pub sha256: String,
    pub int8: QuantizedRun,
}

#[derive(Debug, Deserialize)]
pub struct QuantizedRun {
    pub sets: std::collections::BTreeMap<String, PixelScores>,
}

impl ExportScores {
    /// The file and the test scores Python measured for the model whose version (the start of
    /// its SHA-256) is `version`: the fp32 export's or the quantized model's.
    pub fn scored(
        &self,
        version: &str,
    ) -> Option<(&str, &std::collections::BTreeMap<String, PixelScores>)> {
        match &self.int8 {
            Some(q) if q.sha256.starts_with(version) => Some((&q.model, &q.int8.sets)),
            _ if self.sha256.starts_with(version) => Some((&self.model, &self.test)),
            _ => None,
        }
    }

    /// The test scores of [`Self::scored`].
    pub fn test_of(
        &self,
        version: &str,
    ) -> Option<&std::collections::BTreeMap<String, PixelScores>> {
        self.scored(version).map(|(_, test)| test)
    }
}

#[derive(Debug, Serialize)]
pub struct SetResult {
    pub name: String,
    pub images: usize,
    pub rust: PixelScores,
    /// The detections the service makes (manifest settings: hysteresis, joining, small regions
    /// dropped) against the labelled cracks.
    pub counts: CrackCounts,
    /// Pixel scores of those detections' masks (what the service stores).
    pub detections: PixelScores,
    pub python: Option<PixelScores>,
    pub seconds: f64,
}

#[derive(Debug, Serialize)]
pub struct DetectionBench {
    pub model: String,
    pub version: String,
    pub machine: String,
    pub threshold: f32,
    /// The crack class's threshold, continue threshold and join gap, as models.toml sets them.
    pub crack_settings: String,
    pub tile: u32,
    pub overlap: u32,
    pub tile_ms_median: f64,
    pub tile_runs: usize,
    pub photo_size: [u32; 2],
    pub photo_s_median: f64,
    pub photo_runs: usize,
    pub photo_detections: usize,
    pub peak_rss_mib_before_photo: f64,
    pub peak_rss_mib: f64,
    pub sets: Vec<SetResult>,
    pub ruler: Vec<RulerResult>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Scores one test set through the Rust path: the probability map at the threshold (the
/// model card's figures), and the detections the service makes from it.
pub fn score_set(
    segmenter: &Segmenter,
    data: &Path,
    files: &ListedSet,
    class: &str,
    tiling: Tiling,
) -> anyhow::Result<(PixelScores, PixelScores, CrackCounts)> {
    let index = segmenter
        .reported
        .iter()
        .position(|r| r.class == class)
        .ok_or_else(|| anyhow::anyhow!("{} does not report {class:?}", segmenter.name))?;
    let threshold = segmenter.reported[index].threshold;
    let mut tally = PixelTally::default();
    let mut stored = PixelTally::default();
    let mut counts = CrackCounts::default();
    for [image, label] in &files.pairs {
        let bgr = read_upright(&data.join(image))?;
        let p = segmenter.probabilities(&bgr, tiling)?;
        let (w, h, truth) = read_label(&data.join(label), &files.crack)?;
        anyhow::ensure!(
            (w, h) == (p.width, p.height),
            "{label}: {w}×{h}, its photo {}×{}",
            p.width,
            p.height
        );
        let predicted: Vec<u8> = p.maps[index]
            .iter()
            .map(|&v| u8::from(v >= threshold))
            .collect();
        tally.add(&predicted, &truth, w as usize);
        let found: Vec<_> = segmenter
            .instances(&p)?
            .into_iter()
            .filter(|f| f.class == class)
            .collect();
        stored.add(&union_of(&found, w, h), &truth, w as usize);
        let boxes: Vec<([u32; 4], &[u8])> =
            found.iter().map(|f| (f.bbox, f.crop.as_slice())).collect();
        counts.add(&truth, w as usize, &boxes);
    }
    Ok((tally.scores(), stored.scores(), counts))
}

/// A 12 MP photo of real surfaces: uav75's photos side by side (8 × 6 of 512 px).
fn twelve_megapixels(data: &Path, out: &Path) -> anyhow::Result<PathBuf> {
    let mut photos = Vec::new();
    for dir in ["uav75/train_img", "uav75/val_img"] {
        let mut names: Vec<_> = std::fs::read_dir(data.join(dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
            .collect();
        names.sort();
        photos.extend(names);
    }
    anyhow::ensure!(
        !photos.is_empty(),
        "no uav75 photos under {}",
        data.display()
    );
    let (cols, rows, cell) = (8u32, 6u32, 512u32);
    let mut canvas = image::RgbImage::new(cols * cell, rows * cell);
    for r in 0..rows {
        for c in 0..cols {
            let photo = &photos[((r * cols + c) as usize) % photos.len()];
            let img = image::open(photo)?.to_rgb8();
            let img =
                image::imageops::resize(&img, cell, cell, image::imageops::FilterType::Triangle);
            image::imageops::replace(&mut canvas, &img, i64::from(c * cell), i64::from(r * cell));
        }
    }
    std::fs::create_dir_all(out)?;
    let path = out.join("photo-12mp.jpg");
    let mut file = std::io::BufWriter::new(std::fs::File::create(&path)?);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut file, 92).encode_image(&canvas)?;
    Ok(path)
}

/// The crack model's coarse-to-fine gate swept on labelled photos larger than a tile (a
/// [`ListedSet`] file, e.g. uavcrack's source photos reassembled from their tiles): each photo
/// once through every tile at full resolution, then gated at every coarse scale and threshold,
/// each scored against the labels and against the full pass, with the tiles run and the time.
#[derive(Debug, Serialize)]
pub struct GateSweep {
    pub model: String,
    pub version: String,
    pub machine: String,
    pub photos: usize,
    pub rows: Vec<GateRow>,
}

#[derive(Debug, Serialize)]
pub struct GateRow {
    /// (coarse scale, threshold); None: every tile at full resolution (the reference).
    pub gate: Option<(f32, f32)>,
    pub tiles_run: usize,
    pub tiles: usize,
    /// The crack map at its threshold against the labels (pooled pixels).
    pub truth: PixelScores,
    /// The share of the full pass's crack pixels (at the threshold) the gated pass keeps.
    pub kept: f64,
    /// Seconds for all the photos.
    pub seconds: f64,
}

pub fn gate_sweep(
    opts: &DetectionBenchOptions,
    files: &Path,
    scales: &[f32],
    thresholds: &[f32],
) -> anyhow::Result<GateSweep> {
    let segmenter = crack_model(opts)?;
    let index = segmenter
        .reported
        .iter()
        .position(|r| r.class == "crack")
        .unwrap_or(0);
    let threshold = segmenter.reported[index].threshold;
    let sets: std::collections::BTreeMap<String, ListedSet> =
        serde_json::from_slice(&std::fs::read(files)?)?;
    let mut gates: Vec<Option<(f32, f32)>> = vec![None];
    for &scale in scales {
        anyhow::ensure!(
            scale > 0.0 && scale < 1.0,
            "coarse scale {scale}: in (0, 1)"
        );
        gates.extend(thresholds.iter().map(|&t| Some((scale, t))));
    }
    #[derive(Default, Clone)]
    struct Row {
        tally: PixelTally,
        kept: u64,
        reference: u64,
        run: usize,
        all: usize,
        seconds: f64,
    }
    let mut rows = vec![Row::default(); gates.len()];
    let mut photos = 0;
    for set in sets.values() {
        for [image, label] in &set.pairs {
            let bgr = read_upright(&opts.data.join(image))?;
            let (w, _, truth) = read_label(&opts.data.join(label), &set.crack)?;
            photos += 1;
            let mut full: Option<(Vec<u8>, u64)> = None;
            for (gate, row) in gates.iter().zip(rows.iter_mut()) {
                let started = Instant::now();
                let (p, run, all) = match gate {
                    None => segmenter.tiled(&bgr, opts.tiling, None)?,
                    Some((scale, t)) => segmenter.probabilities_gated(
                        &bgr,
                        opts.tiling,
                        trestle_vision::detect::Gate {
                            scale: *scale,
                            threshold: *t,
                        },
                    )?,
                };
                row.seconds += started.elapsed().as_secs_f64();
                let predicted: Vec<u8> = p.maps[index]
                    .iter()
                    .map(|&v| u8::from(v >= threshold))
                    .collect();
                row.tally.add(&predicted, &truth, w as usize);
                // The first row is every tile at full resolution: the reference.
                let (reference, count) = full.get_or_insert_with(|| {
                    let count = predicted.iter().filter(|p| **p == 1).count() as u64;
                    (predicted.clone(), count)
                });
                row.kept += reference
                    .iter()
                    .zip(&predicted)
                    .filter(|(r, p)| **r == 1 && **p == 1)
                    .count() as u64;
                row.reference += *count;
                row.run += run;
                row.all += all;
            }
            eprintln!("bench-detection: gate sweep: {image}");
        }
    }
    Ok(GateSweep {
        model: segmenter.name.clone(),
        version: segmenter.version.clone(),
        machine: format!(
            "{} cores, {}; one ONNX Runtime session, 1 intra-op thread",
            trestle_core::machine::cores(),
            trestle_core::machine::cpu_model()
        ),
        photos,
        rows: gates
            .into_iter()
            .zip(rows)
            .map(|(gate, r)| GateRow {
                gate,
                tiles_run: r.run,
                tiles: r.all,
                truth: r.tally.scores(),
                kept: r.kept as f64 / r.reference.max(1) as f64,
                seconds: r.seconds,
            })
            .collect(),
    })
}

impl GateSweep {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Coarse to fine: the crack model's gate swept\n\nModel {} ({}), {} labelled photos; {}.\n\n\
             The crack map at its threshold, against the labels (pooled pixels) and against the full-resolution pass (kept: the share of its crack pixels the gated pass still finds).\n\n\
             | gate (coarse scale, threshold) | tiles run | IoU | precision at 2 px | recall at 2 px | F1 at 2 px | kept | seconds, all photos |\n|---|---|---|---|---|---|---|---|\n",
            self.model, self.version, self.photos, self.machine
        );
        for r in &self.rows {
            s += &format!(
                "| {} | {} of {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.1} |\n",
                r.gate
                    .map_or("none: every tile".to_string(), |(scale, t)| format!(
                        "{scale}, {t}"
                    )),
                r.tiles_run,
                r.tiles,
                r.truth.iou,
                r.truth.precision_2px,
                r.truth.recall_2px,
                r.truth.f1_2px,
                r.kept,
                r.seconds
            );
        }
        s
    }
}

/// The crack model's hysteresis and joining swept on `files` ([`super::joining`]).
pub fn sweep(opts: &DetectionBenchOptions, files: &Path) -> anyhow::Result<super::joining::Sweep> {
    let segmenter = crack_model(opts)?;
    super::joining::run(&segmenter, &opts.data, files, opts.tiling)
}

/// The manifest's crack model, loaded with one session (what the sweeps run).
fn crack_model(opts: &DetectionBenchOptions) -> anyhow::Result<Arc<Segmenter>> {
    trestle_vision::runtime::load(&opts.models, &opts.onnxruntime, opts.load)
        .segmenters
        .iter()
        .find(|s| s.reported.iter().any(|r| r.class == "crack"))
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("models.toml lists no crack model"))
}

pub fn run(opts: &DetectionBenchOptions) -> anyhow::Result<DetectionBench> {
    let export: ExportScores = serde_json::from_slice(&std::fs::read(&opts.scores)?)?;
    let runtime = trestle_vision::runtime::load(&opts.models, &opts.onnxruntime, opts.load);
    if let Some(m) = runtime.models.iter().find(|m| !m.loaded) {
        anyhow::bail!("model {} not loaded: {:?}", m.name, m.error);
    }
    let reporting = |class: &str| {
        runtime
            .segmenters
            .iter()
            .find(|s| s.reported.iter().any(|r| r.class == class))
            .cloned()
    };
    let segmenter: Arc<Segmenter> =
        reporting("crack").ok_or_else(|| anyhow::anyhow!("models.toml lists no crack model"))?;
    let (model_file, python) = export.scored(&segmenter.version).ok_or_else(|| {
        anyhow::anyhow!(
            "{} scores model {} (and its quantization {:?}); models.toml loads version {}",
            opts.scores.display(),
            export.sha256,
            export.int8.as_ref().map(|q| &q.sha256),
            segmenter.version
        )
    })?;
    let ruler = match (&opts.rulers, reporting("ruler")) {
        (Some(dir), Some(model)) => {
            let sides = if opts.ruler_max_sides.is_empty() {
                vec![model.max_side]
            } else {
                opts.ruler_max_sides.clone()
            };
            score_rulers(&model, dir, &opts.ruler_scores, &sides, opts)?
        }
        (Some(_), None) => anyhow::bail!("--rulers given, but models.toml lists no ruler model"),
        _ => Vec::new(),
    };
    let tile = opts.tiling.side(segmenter.tile);

    // One tile: a real photo, as large as a tile.
    let files = export
        .test_files
        .get("uav75")
        .ok_or_else(|| anyhow::anyhow!("the scores list no uav75 test files"))?;
    let first = read_upright(&opts.data.join(&files.pairs[0][0]))?;
    let mut tile_ms = Vec::new();
    for _ in 0..opts.tile_runs.max(1) {
        let started = Instant::now();
        let p = segmenter.probabilities(&first, opts.tiling)?;
        segmenter.instances(&p)?;
        tile_ms.push(started.elapsed().as_secs_f64() * 1000.0);
    }

    let mut sets = Vec::new();
    if let Some(unknown) = opts
        .sets
        .iter()
        .find(|n| !export.test_files.contains_key(*n))
    {
        anyhow::bail!("the scores list no test set {unknown:?}");
    }
    for (name, files) in &export.test_files {
        if !opts.sets.is_empty() && !opts.sets.contains(name) {
            continue;
        }
        let started = Instant::now();
        let (rust, detections, counts) =
            score_set(&segmenter, &opts.data, files, "crack", opts.tiling)?;
        eprintln!("bench-detection: {name}: {rust:?} {counts:?}");
        sets.push(SetResult {
            name: name.clone(),
            images: files.pairs.len(),
            rust,
            detections,
            counts,
            python: python.get(name).cloned(),
            seconds: started.elapsed().as_secs_f64(),
        });
    }

    let before = super::peak_rss_mib();
    let photo = twelve_megapixels(&opts.data, &opts.work)?;
    let mut photo_s = Vec::new();
    let mut photo_size = [0, 0];
    let mut detections = 0;
    // As the detect task does it: the photo read once, every detection model on it in turn.
    for _ in 0..opts.photo_runs.max(1) {
        let started = Instant::now();
        detections = 0;
        let bgr = read_upright(&photo)?;
        for s in &runtime.segmenters {
            let ((w, h), found) = s.detect_image(&bgr, opts.tiling)?;
            photo_size = [w, h];
            detections += found.len();
        }
        photo_s.push(started.elapsed().as_secs_f64());
    }
    Ok(DetectionBench {
        model: model_file.to_string(),
        version: segmenter.version.clone(),
        machine: format!(
            "{} cores, {}; one ONNX Runtime session, 1 intra-op thread",
            trestle_core::machine::cores(),
            trestle_core::machine::cpu_model()
        ),
        threshold: export.threshold,
        crack_settings: segmenter
            .reported
            .iter()
            .find(|r| r.class == "crack")
            .map(|r| {
                format!(
                    "threshold {}, continue threshold {}, join gap {}, branch gap {}",
                    r.threshold,
                    r.continue_threshold
                        .map_or("none".into(), |v| format!("{v:.2}")),
                    r.join_gap.map_or("none".into(), |v| format!("{v} px")),
                    r.branch_gap.map_or("none".into(), |v| format!("{v} px"))
                )
            })
            .unwrap_or_default(),
        tile,
        overlap: opts.tiling.overlap,
        tile_ms_median: median(tile_ms),
        tile_runs: opts.tile_runs.max(1),
        photo_size,
        photo_s_median: median(photo_s),
        photo_runs: opts.photo_runs.max(1),
        photo_detections: detections,
        peak_rss_mib_before_photo: before,
        peak_rss_mib: super::peak_rss_mib(),
        sets,
        ruler,
    })
}

#[derive(Debug, Deserialize)]
struct RulerTruth {
    /// Pixels per millimetre of each ruler drawn (gauges are not listed).
    px_per_mm: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct RulerExport {
    sha256: String,
    /// How many renders its test set holds (its figures apply to that set only).
    test_renders: usize,
    test: RulerExportScores,
}

#[derive(Debug, Deserialize)]
struct RulerExportScores {
    iou: f64,
    ap50: f64,
}

/// Truths matched at IoU 0.5 by the predictions taken best first, each truth once (the true
/// positives of [`ap50`] at its last point).
pub fn recalled(predictions: &[(f64, usize, usize)], ious: &[Vec<Vec<f64>>]) -> usize {
    matched_at_50(predictions, ious)
        .iter()
        .filter(|&&tp| tp)
        .count()
}

/// VOC all-point AP at IoU 0.5. `predictions`: (score, image, index into that image's found);
/// `ious[image][found][truth]`.
pub fn ap50(predictions: &[(f64, usize, usize)], ious: &[Vec<Vec<f64>>], truths: usize) -> f64 {
    if truths == 0 {
        return 0.0;
    }
    let (mut tp, mut curve) = (0usize, Vec::new());
    for (n, hit) in matched_at_50(predictions, ious).iter().enumerate() {
        tp += usize::from(*hit);
        curve.push((tp as f64 / truths as f64, tp as f64 / (n + 1) as f64));
    }
    let mut ap = 0.0;
    let mut previous = 0.0;
    for k in 0..curve.len() {
        let precision = curve[k..].iter().map(|c| c.1).fold(0.0, f64::max);
        ap += (curve[k].0 - previous) * precision;
        previous = curve[k].0;
    }
    ap
}

/// Whether each prediction, taken best score first, is a true positive at IoU 0.5: its best
/// truth reaches 0.5 and no better-scored prediction took that truth.
fn matched_at_50(predictions: &[(f64, usize, usize)], ious: &[Vec<Vec<f64>>]) -> Vec<bool> {
    let mut order: Vec<_> = predictions.to_vec();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut used: Vec<Vec<bool>> = ious
        .iter()
        .map(|found| vec![false; found.first().map_or(0, Vec::len)])
        .collect();
    order
        .iter()
        .map(|(_, image, k)| {
            let row = &ious[*image][*k];
            let best = (0..row.len()).max_by(|&a, &b| row[a].total_cmp(&row[b]));
            match best.filter(|&j| row[j] >= 0.5 && !used[*image][j]) {
                Some(j) => {
                    used[*image][j] = true;
                    true
                }
                None => false,
            }
        })
        .collect()
}

/// The ruler model on a rendered set at each of `sides` (the long side photos are scaled down
/// to; None: native scale), one result each; every photo and label is read once for all.
fn score_rulers(
    segmenter: &Segmenter,
    dir: &Path,
    scores: &Path,
    sides: &[Option<u32>],
    opts: &DetectionBenchOptions,
) -> anyhow::Result<Vec<RulerResult>> {
    let truth: std::collections::BTreeMap<String, RulerTruth> =
        serde_json::from_slice(&std::fs::read(dir.join("truth.json"))?)?;
    let export: Option<RulerExport> = std::fs::read(scores)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    if let Some(e) = &export {
        anyhow::ensure!(
            e.sha256.starts_with(&segmenter.version),
            "{} is for model {}, models.toml loads {}",
            scores.display(),
            e.sha256,
            segmenter.version
        );
    }
    #[derive(Default)]
    struct Side {
        tally: PixelTally,
        predictions: Vec<(f64, usize, usize)>,
        ious: Vec<Vec<Vec<f64>>>,
        errors: Vec<f64>,
        ms: Vec<f64>,
    }
    let mut runs: Vec<Side> = sides.iter().map(|_| Side::default()).collect();
    let mut total = 0usize;
    for (image, (name, t)) in truth.iter().enumerate() {
        let started = Instant::now();
        let bgr = read_upright(&dir.join(format!("{name}.jpg")))?;
        let read_ms = started.elapsed().as_secs_f64() * 1000.0;
        let ids = image::open(dir.join(format!("{name}.png")))?.to_luma8();
        let n = ids.pixels().map(|p| p[0]).max().unwrap_or(0) as usize;
        total += n;
        let mut sizes = vec![0u64; n + 1];
        for p in ids.pixels() {
            sizes[p[0] as usize] += 1;
        }
        let truth_mask: Vec<u8> = ids.pixels().map(|p| u8::from(p[0] > 0)).collect();
        for (&max_side, run) in sides.iter().zip(runs.iter_mut()) {
            let started = Instant::now();
            let p = segmenter.probabilities_at(&bgr, opts.tiling, max_side)?;
            let (w, h) = (p.width, p.height);
            let found = segmenter.instances(&p)?;
            // Time per photo: read, tiled, regions.
            run.ms
                .push(read_ms + started.elapsed().as_secs_f64() * 1000.0);
            anyhow::ensure!(ids.dimensions() == (w, h), "{name}: label size");
            let mut predicted = vec![0u8; truth_mask.len()];
            let mut per_found = Vec::new();
            for (k, f) in found.iter().enumerate() {
                let [x0, y0, cw, ch] = f.bbox;
                let mut inter = vec![0u64; n + 1];
                for y in 0..ch {
                    for x in 0..cw {
                        if f.crop[(y * cw + x) as usize] != 0 {
                            let at = ((y0 + y) * w + x0 + x) as usize;
                            predicted[at] = 1;
                            inter[ids.as_raw()[at] as usize] += 1;
                        }
                    }
                }
                let row = (1..=n)
                    .map(|id| inter[id] as f64 / (f.area + sizes[id] - inter[id]).max(1) as f64)
                    .collect();
                per_found.push(row);
                run.predictions.push((f.score, image, k));
            }
            run.ious.push(per_found);
            run.tally.add(&predicted, &truth_mask, w as usize);
            let rulers: Vec<_> = found.iter().filter(|f| f.class == "ruler").collect();
            if let Some(read) = trestle_vision::scale::read(&bgr, &rulers)? {
                // Against the nearest of the rulers drawn (a gauge alone has no scale to read).
                let error = t
                    .px_per_mm
                    .iter()
                    .map(|px| (read * px - 1.0).abs())
                    .fold(f64::INFINITY, f64::min);
                run.errors.push(error);
            }
        }
    }
    Ok(sides
        .iter()
        .zip(runs)
        .map(|(&max_side, mut run)| {
            run.errors.sort_by(f64::total_cmp);
            // The export's figures are of its own test set, at native scale.
            let export = export
                .as_ref()
                .filter(|e| e.test_renders == truth.len() && max_side.is_none());
            RulerResult {
                model: segmenter.name.clone(),
                version: segmenter.version.clone(),
                max_side,
                recalled: recalled(&run.predictions, &run.ious),
                images: truth.len(),
                rulers: total,
                iou: run.tally.scores().iou,
                ap50: ap50(&run.predictions, &run.ious, total),
                python_iou: export.map(|e| e.test.iou),
                python_ap50: export.map(|e| e.test.ap50),
                scale_read: run.errors.len(),
                scale_median_error: run.errors.get(run.errors.len() / 2).copied(),
                scale_within_5pct: run.errors.iter().filter(|e| **e <= 0.05).count(),
                tile_ms_median: median(run.ms),
            }
        })
        .collect())
}

impl DetectionBench {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Detection bench: {} ({})\n\nMachine: {}. Tiles {} px, overlap {} px, crack threshold {}.\n\n",
            self.model, self.version, self.machine, self.tile, self.overlap, self.threshold
        );
        s += &format!(
            "| timing | median | runs |\n|---|---|---|\n| one 512×512 photo, crack model (one tile, regions included) | {:.0} ms | {} |\n| one {}×{} photo ({:.1} MP, read, tiled, regions; every model of models.toml) | {:.2} s | {} |\n\n",
            self.tile_ms_median,
            self.tile_runs,
            self.photo_size[0],
            self.photo_size[1],
            f64::from(self.photo_size[0]) * f64::from(self.photo_size[1]) / 1e6,
            self.photo_s_median,
            self.photo_runs
        );
        s += &format!(
            "Peak RSS of the bench process: {:.0} MiB before the 12 MP photo, {:.0} MiB after ({} regions found on it).\n\n",
            self.peak_rss_mib_before_photo, self.peak_rss_mib, self.photo_detections
        );
        s += "Test scores, crack class, through the Rust path (Python's export figures beside them):\n\n";
        s += "| test set | images | IoU | accuracy | pixel accuracy | F1 @ 2 px | IoU (Python) | F1 @ 2 px (Python) | time |\n|---|---|---|---|---|---|---|---|---|\n";
        for set in &self.sets {
            let py = |f: fn(&PixelScores) -> f64| {
                set.python
                    .as_ref()
                    .map_or("–".to_string(), |p| format!("{:.3}", f(p)))
            };
            s += &format!(
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} | {:.0} s |\n",
                set.name,
                set.images,
                set.rust.iou,
                set.rust.accuracy,
                set.rust.pixel_accuracy,
                set.rust.f1_2px,
                py(|p| p.iou),
                py(|p| p.f1_2px),
                set.seconds
            );
        }
        s += &format!(
            "\nThe detections the service stores (models.toml's settings: {}), against the labelled cracks (ARCHITECTURE.md: a component of the label after a 7x7 dilation holding at least 30 labelled pixels; a detection is on it when it touches that component):\n\n\
             | test set | IoU | precision @ 2 px | recall @ 2 px | labelled cracks | detections | per labelled crack | pieces per found crack | split | merged | on no labelled crack | photos with a labelled crack and no detection |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
            self.crack_settings
        );
        for set in &self.sets {
            let (d, c) = (&set.detections, &set.counts);
            s += &format!(
                "| {} | {:.3} | {:.3} | {:.3} | {} | {} | {:.2} | {:.2} | {} | {} | {} | {} of {} |\n",
                set.name,
                d.iou,
                d.precision_2px,
                d.recall_2px,
                c.labelled,
                c.detections,
                c.per_labelled(),
                c.pieces_per_found(),
                c.split,
                c.merged,
                c.unlabelled,
                c.photos_missed,
                c.photos
            );
        }
        if let Some(r) = self.ruler.first() {
            let py = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
            s += &format!(
                "\nRuler model {} ({}) on {} rendered photos ({} rulers and gauges; trained and tested on rendered rulers only), through the Rust path, \
                 at each long side the photos were scaled down to before tiling (`max_side`; native: none):\n\n\
                 | max_side | ruler IoU | AP50 | recalled at IoU 0.5 | IoU (Python) | AP50 (Python) | scale read | within 5 % | median error | time per photo |\n|---|---|---|---|---|---|---|---|---|---|\n",
                r.model, r.version, r.images, r.rulers
            );
            for r in &self.ruler {
                s += &format!(
                    "| {} | {:.3} | {:.3} | {} of {} | {} | {} | {} of {} | {} | {} | {:.0} ms |\n",
                    r.max_side.map_or("native".to_string(), |m| m.to_string()),
                    r.iou,
                    r.ap50,
                    r.recalled,
                    r.rulers,
                    py(r.python_iou),
                    py(r.python_ap50),
                    r.scale_read,
                    r.images,
                    r.scale_within_5pct,
                    r.scale_median_error
                        .map_or("–".to_string(), |e| format!("{:.1} %", e * 100.0)),
                    r.tile_ms_median
                );
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ap50_is_the_voc_all_point_area() {
        // Image 0: one truth, found by the best prediction; a second prediction misses.
        // Image 1: two truths, one found.
        let ious = vec![vec![vec![0.8], vec![0.3]], vec![vec![0.6, 0.1]]];
        let predictions = [(0.9, 0, 0), (0.8, 0, 1), (0.7, 1, 0)];
        let ap = ap50(&predictions, &ious, 3);
        assert!(
            (ap - (1.0 / 3.0 + (1.0 / 3.0) * (2.0 / 3.0))).abs() < 1e-9,
            "{ap}"
        );
        // The same truth found twice counts once.
        let twice = vec![vec![vec![0.9], vec![0.8]]];
        assert!((ap50(&[(0.9, 0, 0), (0.8, 0, 1)], &twice, 1) - 1.0).abs() < 1e-9);
        assert_eq!(ap50(&[], &[], 0), 0.0);
    }
}

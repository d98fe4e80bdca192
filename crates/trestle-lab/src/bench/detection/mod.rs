//! `trestle-lab bench-detection`: the bundled crack model through the service's own Rust path
//! (tiling, blending, thresholds, regions). It recomputes the model card's test scores on the
//! same test files the Python export scored (listed in `models/crack-seg.scores.json`), and
//! times one 512×512 tile and one 12 MP photo (median of several runs), with the peak memory.

mod gate;
mod rulers;
#[cfg(test)]
mod tests;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::labels::{read_label, union_of};
use crate::eval::{CrackCounts, PixelScores, PixelTally};
use crate::simulate::source::ListedSet;
pub use gate::*;
pub use rulers::*;
use trestle_vision::detect::{read_upright, Gate, Segmenter, Tiling};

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
    /// The passes the ruler model is scored with (`--ruler-max-side`), one row each; empty: the
    /// manifest's own `max_side` and gate.
    pub ruler_passes: Vec<RulerPass>,
    /// `detection.execution_provider` and `detection.full_precision`, one session.
    pub load: trestle_vision::runtime::LoadOptions,
    /// The export's test sets scored (empty: all).
    pub sets: Vec<String>,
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
    /// Each model's share of the photo: (model name, median seconds of its `detect_image`).
    pub photo_model_s: Vec<(String, f64)>,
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
            let passes = if opts.ruler_passes.is_empty() {
                vec![RulerPass {
                    max_side: model.max_side,
                    gate: model.gate,
                }]
            } else {
                opts.ruler_passes.clone()
            };
            score_rulers(&model, dir, &opts.ruler_scores, &passes, opts)?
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
    let mut model_s = vec![Vec::new(); runtime.segmenters.len()];
    let mut photo_size = [0, 0];
    let mut detections = 0;
    // As the detect task does it: the photo read once, every detection model on it in turn.
    for _ in 0..opts.photo_runs.max(1) {
        let started = Instant::now();
        detections = 0;
        let bgr = read_upright(&photo)?;
        for (s, times) in runtime.segmenters.iter().zip(&mut model_s) {
            let model_started = Instant::now();
            let ((w, h), found) = s.detect_image(&bgr, opts.tiling)?;
            times.push(model_started.elapsed().as_secs_f64());
            photo_size = [w, h];
            detections += found.len();
        }
        photo_s.push(started.elapsed().as_secs_f64());
    }
    let photo_model_s = runtime
        .segmenters
        .iter()
        .zip(model_s)
        .map(|(s, times)| (s.name.clone(), median(times)))
        .collect();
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
                    "threshold {}, continue threshold {}, join gap {}, branch gap {}, shortest {}",
                    r.threshold,
                    r.continue_threshold
                        .map_or("none".into(), |v| format!("{v:.2}")),
                    r.join_gap.map_or("none".into(), |v| format!("{v} px")),
                    r.branch_gap.map_or("none".into(), |v| format!("{v} px")),
                    r.min_length.map_or("none".into(), |v| format!("{v} px"))
                )
            })
            .unwrap_or_default(),
        tile,
        overlap: opts.tiling.overlap,
        tile_ms_median: median(tile_ms),
        tile_runs: opts.tile_runs.max(1),
        photo_size,
        photo_s_median: median(photo_s),
        photo_model_s,
        photo_runs: opts.photo_runs.max(1),
        photo_detections: detections,
        peak_rss_mib_before_photo: before,
        peak_rss_mib: super::peak_rss_mib(),
        sets,
        ruler,
    })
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
        if !self.photo_model_s.is_empty() {
            let each: Vec<String> = self
                .photo_model_s
                .iter()
                .map(|(name, s)| format!("{name} {s:.2} s"))
                .collect();
            s += &format!(
                "Of that photo, each model's median: {} (the rest is reading the photo).\n\n",
                each.join(", ")
            );
        }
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
        s += &ruler_table(&self.ruler);
        s
    }
}

//! `trestle bench-detection`: the bundled crack model through the service's own Rust path
//! (tiling, blending, thresholds, regions). It recomputes the model card's test scores on the
//! same test files the Python export scored (listed in `models/crack-seg.scores.json`), and
//! times one 512×512 tile and one 12 MP photo (median of several runs), with the peak memory.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::eval::{CrackCounts, PixelScores, PixelTally};
use crate::simulate::source::ListedSet;
use crate::vision::detect::{read_upright, Segmenter, Tiling};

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
    /// `detection.execution_provider`.
    pub execution_provider: crate::config::ExecutionProvider,
}

/// The ruler model on its rendered test set, through the Rust path.
#[derive(Debug, Serialize)]
pub struct RulerResult {
    pub model: String,
    pub version: String,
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
    pub ruler: Option<RulerResult>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The crack pixels of a label file, by the set's rule.
pub fn read_label(path: &Path, rule: &str) -> anyhow::Result<(u32, u32, Vec<u8>)> {
    let img = image::open(path)?;
    let (w, h) = (img.width(), img.height());
    let mask = match rule {
        "red==255" => img
            .to_rgba8()
            .pixels()
            .map(|p| u8::from(p[0] == 255))
            .collect(),
        "luma>=128" => img
            .to_luma8()
            .pixels()
            .map(|p| u8::from(p[0] >= 128))
            .collect(),
        other => anyhow::bail!("unknown crack rule {other:?}"),
    };
    Ok((w, h, mask))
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

/// The union of detections' masks over a `w`×`h` photo, 0/1.
pub fn union_of(found: &[crate::vision::detect::Found], w: u32, h: u32) -> Vec<u8> {
    let mut out = vec![0u8; (w * h) as usize];
    for f in found {
        let [x0, y0, fw, fh] = f.bbox;
        for y in 0..fh {
            for x in 0..fw {
                if f.crop[(y * fw + x) as usize] != 0 {
                    out[((y0 + y) * w + x0 + x) as usize] = 1;
                }
            }
        }
    }
    out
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
    let runtime =
        crate::vision::runtime::load(&opts.models, &opts.onnxruntime, 1, opts.execution_provider);
    let segmenter = runtime
        .segmenters
        .iter()
        .find(|s| s.reported.iter().any(|r| r.class == "crack"))
        .ok_or_else(|| anyhow::anyhow!("models.toml lists no crack model"))?;
    super::joining::run(segmenter, &opts.data, files, opts.tiling)
}

pub fn run(opts: &DetectionBenchOptions) -> anyhow::Result<DetectionBench> {
    let export: ExportScores = serde_json::from_slice(&std::fs::read(&opts.scores)?)?;
    let runtime =
        crate::vision::runtime::load(&opts.models, &opts.onnxruntime, 1, opts.execution_provider);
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
    let ruler = match (&opts.rulers, reporting("ruler")) {
        (Some(dir), Some(model)) => Some(score_rulers(&model, dir, &opts.ruler_scores, opts)?),
        (Some(_), None) => anyhow::bail!("--rulers given, but models.toml lists no ruler model"),
        _ => None,
    };
    let tile = if opts.tiling.tile == 0 {
        segmenter.tile
    } else {
        opts.tiling.tile
    };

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
    for (name, files) in &export.test_files {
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
            python: export.test.get(name).cloned(),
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
    DetectionBench {
        model: export.model,
        version: segmenter.version.clone(),
        machine: format!(
            "{} cores, {}; one ONNX Runtime session, 1 intra-op thread",
            crate::config::cores(),
            crate::config::cpu_model()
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
    }
    .checked(&export.sha256)
}

#[derive(Debug, Deserialize)]
struct RulerTruth {
    /// Pixels per millimetre of each ruler drawn (gauges are not listed).
    px_per_mm: Vec<f64>,
}

#[derive(Debug, Deserialize)]
struct RulerExport {
    sha256: String,
    test: RulerExportScores,
}

#[derive(Debug, Deserialize)]
struct RulerExportScores {
    iou: f64,
    ap50: f64,
}

/// VOC all-point AP at IoU 0.5. `predictions`: (score, image, index into that image's found);
/// `ious[image][found][truth]`.
pub fn ap50(predictions: &[(f64, usize, usize)], ious: &[Vec<Vec<f64>>], truths: usize) -> f64 {
    if truths == 0 {
        return 0.0;
    }
    let mut order: Vec<_> = predictions.to_vec();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut used: Vec<Vec<bool>> = ious
        .iter()
        .map(|found| vec![false; found.first().map_or(0, Vec::len)])
        .collect();
    let (mut tp, mut curve) = (0usize, Vec::new());
    for (n, (_, image, k)) in order.iter().enumerate() {
        let row = &ious[*image][*k];
        let best = (0..row.len()).max_by(|&a, &b| row[a].total_cmp(&row[b]));
        if let Some(j) = best.filter(|&j| row[j] >= 0.5 && !used[*image][j]) {
            used[*image][j] = true;
            tp += 1;
        }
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

fn score_rulers(
    segmenter: &Segmenter,
    dir: &Path,
    scores: &Path,
    opts: &DetectionBenchOptions,
) -> anyhow::Result<RulerResult> {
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
    let mut tally = PixelTally::default();
    let (mut predictions, mut ious, mut total) = (Vec::new(), Vec::new(), 0usize);
    let (mut errors, mut tile_ms) = (Vec::new(), Vec::new());
    for (image, (name, t)) in truth.iter().enumerate() {
        let photo = dir.join(format!("{name}.jpg"));
        let started = Instant::now();
        let bgr = read_upright(&photo)?;
        let ((w, h), found) = segmenter.detect_image(&bgr, opts.tiling)?;
        tile_ms.push(started.elapsed().as_secs_f64() * 1000.0);
        let ids = image::open(dir.join(format!("{name}.png")))?.to_luma8();
        anyhow::ensure!(ids.dimensions() == (w, h), "{name}: label size");
        let n = ids.pixels().map(|p| p[0]).max().unwrap_or(0) as usize;
        total += n;
        let truth_mask: Vec<u8> = ids.pixels().map(|p| u8::from(p[0] > 0)).collect();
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
                .map(|id| {
                    let size = ids.pixels().filter(|p| p[0] as usize == id).count() as u64;
                    inter[id] as f64 / (f.area + size - inter[id]).max(1) as f64
                })
                .collect();
            per_found.push(row);
            predictions.push((f.score, image, k));
        }
        ious.push(per_found);
        tally.add(&predicted, &truth_mask, w as usize);
        let rulers: Vec<_> = found.iter().filter(|f| f.class == "ruler").collect();
        if let Some(read) = crate::vision::scale::read(&bgr, &rulers)? {
            // Against the nearest of the rulers drawn (a gauge alone has no scale to read).
            let error = t
                .px_per_mm
                .iter()
                .map(|px| (read * px - 1.0).abs())
                .fold(f64::INFINITY, f64::min);
            errors.push(error);
        }
    }
    errors.sort_by(f64::total_cmp);
    Ok(RulerResult {
        model: segmenter.name.clone(),
        version: segmenter.version.clone(),
        images: truth.len(),
        rulers: total,
        iou: tally.scores().iou,
        ap50: ap50(&predictions, &ious, total),
        python_iou: export.as_ref().map(|e| e.test.iou),
        python_ap50: export.as_ref().map(|e| e.test.ap50),
        scale_read: errors.len(),
        scale_median_error: errors.get(errors.len() / 2).copied(),
        scale_within_5pct: errors.iter().filter(|e| **e <= 0.05).count(),
        tile_ms_median: median(tile_ms),
    })
}

impl DetectionBench {
    /// The scores file must be of the model that was loaded.
    fn checked(self, sha256: &str) -> anyhow::Result<Self> {
        anyhow::ensure!(
            sha256.starts_with(&self.version),
            "the scores file is for model {sha256}, models.toml loads version {}",
            self.version
        );
        Ok(self)
    }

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
        if let Some(r) = &self.ruler {
            let py = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
            s += &format!(
                "\nRuler model {} ({}) on {} rendered test photos ({} rulers; trained and tested on rendered rulers only), through the Rust path:\n\n\
                 | ruler IoU | AP50 | IoU (Python) | AP50 (Python) | scale read | within 5 % | median error | time per 512×512 photo |\n|---|---|---|---|---|---|---|---|\n\
                 | {:.3} | {:.3} | {} | {} | {} of {} | {} | {} | {:.0} ms |\n",
                r.model,
                r.version,
                r.images,
                r.rulers,
                r.iou,
                r.ap50,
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

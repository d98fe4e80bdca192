//! `trestle bench-detection`: the bundled crack model through the service's own Rust path
//! (tiling, blending, thresholds, regions). It recomputes the model card's test scores on the
//! same test files the Python export scored (listed in `models/crack-seg.scores.json`), and
//! times one 512×512 tile and one 12 MP photo (median of several runs), with the peak memory.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::eval::{PixelScores, PixelTally};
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
}

/// What `export_crack.py` wrote: the model card's figures and the files they came from.
#[derive(Debug, Deserialize)]
pub struct ExportScores {
    pub model: String,
    pub sha256: String,
    pub threshold: f32,
    pub test: std::collections::BTreeMap<String, PixelScores>,
    pub test_files: std::collections::BTreeMap<String, TestFiles>,
}

#[derive(Debug, Deserialize)]
pub struct TestFiles {
    /// `red==255` (uav75) or `luma>=128`.
    pub crack: String,
    /// `[image, label]`, relative to the data root.
    pub pairs: Vec<[String; 2]>,
}

#[derive(Debug, Serialize)]
pub struct SetResult {
    pub name: String,
    pub images: usize,
    pub rust: PixelScores,
    pub python: Option<PixelScores>,
    pub seconds: f64,
}

#[derive(Debug, Serialize)]
pub struct DetectionBench {
    pub model: String,
    pub version: String,
    pub machine: String,
    pub threshold: f32,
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

/// Scores one test set through the Rust path.
pub fn score_set(
    segmenter: &Segmenter,
    data: &Path,
    files: &TestFiles,
    class: &str,
    tiling: Tiling,
) -> anyhow::Result<PixelScores> {
    let index = segmenter
        .reported
        .iter()
        .position(|r| r.class == class)
        .ok_or_else(|| anyhow::anyhow!("{} does not report {class:?}", segmenter.name))?;
    let threshold = segmenter.reported[index].threshold;
    let mut tally = PixelTally::default();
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
    }
    Ok(tally.scores())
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

pub fn run(opts: &DetectionBenchOptions) -> anyhow::Result<DetectionBench> {
    let export: ExportScores = serde_json::from_slice(&std::fs::read(&opts.scores)?)?;
    let runtime = crate::vision::runtime::load(&opts.models, &opts.onnxruntime, 1);
    if let Some(m) = runtime.models.iter().find(|m| !m.loaded) {
        anyhow::bail!("model {} not loaded: {:?}", m.name, m.error);
    }
    let segmenter: Arc<Segmenter> = runtime
        .segmenters
        .first()
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("models.toml lists no semantic model"))?;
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
        let rust = score_set(&segmenter, &opts.data, files, "crack", opts.tiling)?;
        eprintln!("bench-detection: {name}: {rust:?}");
        sets.push(SetResult {
            name: name.clone(),
            images: files.pairs.len(),
            rust,
            python: export.test.get(name).cloned(),
            seconds: started.elapsed().as_secs_f64(),
        });
    }

    let before = super::peak_rss_mib();
    let photo = twelve_megapixels(&opts.data, &opts.work)?;
    let mut photo_s = Vec::new();
    let mut photo_size = [0, 0];
    let mut detections = 0;
    for _ in 0..opts.photo_runs.max(1) {
        let started = Instant::now();
        let ((w, h), found) = segmenter.detect(&photo, opts.tiling)?;
        photo_s.push(started.elapsed().as_secs_f64());
        photo_size = [w, h];
        detections = found.len();
    }
    DetectionBench {
        model: export.model,
        version: segmenter.version.clone(),
        machine: format!(
            "{} cores; one ONNX Runtime session, 1 intra-op thread",
            crate::config::cores()
        ),
        threshold: export.threshold,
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
    }
    .checked(&export.sha256)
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
            "| timing | median | runs |\n|---|---|---|\n| one 512×512 photo (one tile, regions included) | {:.0} ms | {} |\n| one {}×{} photo ({:.1} MP, read, tiled, regions) | {:.2} s | {} |\n\n",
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
        s
    }
}

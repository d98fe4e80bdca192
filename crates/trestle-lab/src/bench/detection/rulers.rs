//! The ruler model scored on its test photos: recall and AP at IoU 0.5 of the boxes, and how
//! the scale read from them compares with the truth's.

use super::*;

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

#[derive(Debug, Deserialize)]
pub(crate) struct RulerTruth {
    /// Pixels per millimetre of each ruler drawn (gauges are not listed).
    pub(crate) px_per_mm: Vec<f64>,
}

#[derive(Debug, Deserialize)]
pub(crate) struct RulerExport {
    sha256: String,
    /// How many renders its test set holds (its figures apply to that set only).
    pub(crate) test_renders: usize,
    pub(crate) test: RulerExportScores,
}

#[derive(Debug, Deserialize)]
pub(crate) struct RulerExportScores {
    pub(crate) iou: f64,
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
pub(crate) fn matched_at_50(
    predictions: &[(f64, usize, usize)],
    ious: &[Vec<Vec<f64>>],
) -> Vec<bool> {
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
pub(crate) fn score_rulers(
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

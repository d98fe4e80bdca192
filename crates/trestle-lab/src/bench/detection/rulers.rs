//! The ruler model scored on its test photos: recall and AP at IoU 0.5 of the boxes, and how
//! the scale read from them compares with the truth's.

use super::*;

/// How the ruler model runs over a photo: scaled to `max_side` (None: native scale), then
/// gated coarse to fine (None: every tile).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RulerPass {
    pub max_side: Option<u32>,
    pub gate: Option<Gate>,
}

impl std::str::FromStr for RulerPass {
    type Err = String;

    /// `2048` (0: native scale), or `2048@0.5:0.1` with the gate's scale and threshold.
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: a long side in px (0: native), optionally @SCALE:THRESHOLD");
        let (side, gate) = s.split_once('@').map_or((s, None), |(a, b)| (a, Some(b)));
        let side: u32 = side.trim().parse().map_err(|_| bad())?;
        let gate = match gate.map(|g| g.split_once(':')) {
            None => None,
            Some(Some((scale, threshold))) => {
                let scale: f32 = scale.trim().parse().map_err(|_| bad())?;
                let threshold: f32 = threshold.trim().parse().map_err(|_| bad())?;
                if !(scale > 0.0 && scale < 1.0 && (0.0..=1.0).contains(&threshold)) {
                    return Err(bad());
                }
                Some(Gate { scale, threshold })
            }
            Some(None) => return Err(bad()),
        };
        Ok(RulerPass {
            max_side: (side > 0).then_some(side),
            gate,
        })
    }
}

impl std::fmt::Display for RulerPass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.max_side {
            Some(side) => write!(f, "{side}")?,
            None => write!(f, "native")?,
        }
        match self.gate {
            Some(g) => write!(f, ", gate {} / {}", g.scale, g.threshold),
            None => Ok(()),
        }
    }
}

/// The ruler model on its rendered test set, through the Rust path.
#[derive(Debug, Serialize)]
pub struct RulerResult {
    pub model: String,
    pub version: String,
    /// The long side photos were scaled down to before tiling (None: native scale).
    pub max_side: Option<u32>,
    /// Coarse to fine over that scaled photo: the gate's scale and threshold (None: every tile).
    pub gate: Option<[f32; 2]>,
    /// The tiles run over all photos (at the pass's scale), of all there are.
    pub tiles_run: usize,
    pub tiles_all: usize,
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

/// The ruler model on a rendered set with each of `passes` (scale and gate), one result each;
/// every photo and label is read once for all.
pub(crate) fn score_rulers(
    segmenter: &Segmenter,
    dir: &Path,
    scores: &Path,
    passes: &[RulerPass],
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
    struct PassRun {
        tally: PixelTally,
        predictions: Vec<(f64, usize, usize)>,
        ious: Vec<Vec<Vec<f64>>>,
        errors: Vec<f64>,
        ms: Vec<f64>,
        tiles: (usize, usize),
    }
    let mut runs: Vec<PassRun> = passes.iter().map(|_| PassRun::default()).collect();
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
        for (pass, run) in passes.iter().zip(runs.iter_mut()) {
            let started = Instant::now();
            let (p, tiles_run, tiles_all) =
                segmenter.scaled(&bgr, opts.tiling, pass.max_side, pass.gate)?;
            run.tiles = (run.tiles.0 + tiles_run, run.tiles.1 + tiles_all);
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
    Ok(passes
        .iter()
        .zip(runs)
        .map(|(pass, mut run)| {
            let max_side = pass.max_side;
            run.errors.sort_by(f64::total_cmp);
            // The export's figures are of its own test set, at native scale.
            let export = export
                .as_ref()
                .filter(|e| e.test_renders == truth.len() && *pass == RulerPass::default());
            RulerResult {
                model: segmenter.name.clone(),
                version: segmenter.version.clone(),
                max_side,
                gate: pass.gate.map(|g| [g.scale, g.threshold]),
                tiles_run: run.tiles.0,
                tiles_all: run.tiles.1,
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

/// The ruler rows of a detection report (none without rulers scored).
pub(crate) fn ruler_table(results: &[RulerResult]) -> String {
    let Some(r) = results.first() else {
        return String::new();
    };
    let py = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
    let mut s = format!(
        "\nRuler model {} ({}) on {} rendered photos ({} rulers and gauges; trained and tested on rendered rulers only), through the Rust path, \
         at each long side the photos were scaled down to before tiling (`max_side`; native: none), and coarse to fine where a gate is given \
         (its coarse pass of the scaled photo at the gate's scale, the tiles where it reaches the gate's threshold run):\n\n\
         | max_side | ruler IoU | AP50 | recalled at IoU 0.5 | IoU (Python) | AP50 (Python) | scale read | within 5 % | median error | tiles run | time per photo |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        r.model, r.version, r.images, r.rulers
    );
    for r in results {
        let pass = RulerPass {
            max_side: r.max_side,
            gate: r.gate.map(|[scale, threshold]| Gate { scale, threshold }),
        };
        s += &format!(
            "| {pass} | {:.3} | {:.3} | {} of {} | {} | {} | {} of {} | {} | {} | {} of {} | {:.0} ms |\n",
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
            r.tiles_run,
            r.tiles_all,
            r.tile_ms_median
        );
    }
    s
}

//! The coarse-to-fine gate swept on validation photos: how much of the fine pass each gate
//! saves, against the crack pixels it loses.

use super::*;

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

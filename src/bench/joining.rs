//! `trestle bench-detection --sweep FILES`: the crack class's hysteresis (continue threshold)
//! and fragment joining (join gap) swept on a labelled set, through the service's own Rust
//! path. Each photo's probabilities are computed once; every setting then finds its detections
//! as the service would ([`found_in`]) and is scored on what the service stores: the union of
//! the detection masks (pixels at 2 px tolerance) and how the detections fall on the labelled
//! cracks ([`CrackCounts`]). Run it on validation files only: the settings are chosen here.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use super::detection::{read_label, TestFiles};
use crate::eval::{CrackCounts, PixelScores, PixelTally};
use crate::vision::detect::{found_in, read_upright, Probabilities, Reported, Segmenter, Tiling};

/// The settings tried: continue thresholds (None: one threshold) × join gaps in px (None: no
/// joining).
pub const CONTINUE: [Option<f32>; 5] = [None, Some(0.5), Some(0.4), Some(0.3), Some(0.2)];
pub const GAPS: [Option<f64>; 5] = [None, Some(10.0), Some(20.0), Some(40.0), Some(80.0)];

#[derive(Debug, Clone, Serialize)]
pub struct Setting {
    pub continue_threshold: Option<f32>,
    pub join_gap: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub setting: Setting,
    pub pixels: PixelScores,
    pub counts: CrackCounts,
    #[serde(skip)]
    tally: PixelTally,
}

#[derive(Debug, Serialize)]
pub struct Sweep {
    pub model: String,
    pub version: String,
    pub threshold: f32,
    pub min_area: u64,
    pub files: String,
    /// Per set, one row per setting; then "pooled" over the sets.
    pub sets: BTreeMap<String, Vec<Row>>,
}

/// The crack class's entry with a setting applied.
fn with(reported: &[Reported], class: &str, s: &Setting) -> Vec<Reported> {
    reported
        .iter()
        .map(|r| {
            let mut r = r.clone();
            if r.class == class {
                r.continue_threshold = s.continue_threshold;
                r.join_gap = s.join_gap;
            }
            r
        })
        .collect()
}

/// Scores every setting on one set's photos.
fn sweep_set(
    segmenter: &Segmenter,
    data: &Path,
    files: &TestFiles,
    settings: &[Setting],
    tiling: Tiling,
) -> anyhow::Result<Vec<Row>> {
    let class = "crack";
    let index = segmenter
        .reported
        .iter()
        .position(|r| r.class == class)
        .ok_or_else(|| anyhow::anyhow!("{} does not report {class:?}", segmenter.name))?;
    let mut tallies = vec![PixelTally::default(); settings.len()];
    let mut counts = vec![CrackCounts::default(); settings.len()];
    for [image, label] in &files.pairs {
        let bgr = read_upright(&data.join(image))?;
        let p = segmenter.probabilities(&bgr, tiling)?;
        let (w, h, truth) = read_label(&data.join(label), &files.crack)?;
        anyhow::ensure!((w, h) == (p.width, p.height), "{label}: size differs");
        // Only the crack map: the others play no part here.
        let one = Probabilities {
            width: p.width,
            height: p.height,
            maps: vec![p.maps[index].clone()],
        };
        let reported = [segmenter.reported[index].clone()];
        for (k, s) in settings.iter().enumerate() {
            let found = found_in(&one, &with(&reported, class, s), segmenter.min_area)?;
            let mut predicted = vec![0u8; (w * h) as usize];
            for f in &found {
                let [x0, y0, fw, fh] = f.bbox;
                for y in 0..fh {
                    for x in 0..fw {
                        if f.crop[(y * fw + x) as usize] != 0 {
                            predicted[((y0 + y) * w + x0 + x) as usize] = 1;
                        }
                    }
                }
            }
            tallies[k].add(&predicted, &truth, w as usize);
            let boxes: Vec<([u32; 4], &[u8])> =
                found.iter().map(|f| (f.bbox, f.crop.as_slice())).collect();
            counts[k].add(&truth, w as usize, &boxes);
        }
    }
    Ok(settings
        .iter()
        .zip(tallies)
        .zip(counts)
        .map(|((s, tally), counts)| Row {
            setting: s.clone(),
            pixels: tally.scores(),
            counts,
            tally,
        })
        .collect())
}

pub fn run(
    segmenter: &Segmenter,
    data: &Path,
    files_path: &Path,
    tiling: Tiling,
) -> anyhow::Result<Sweep> {
    let files: BTreeMap<String, TestFiles> = serde_json::from_slice(&std::fs::read(files_path)?)?;
    let settings: Vec<Setting> = CONTINUE
        .iter()
        .flat_map(|&c| {
            GAPS.iter().map(move |&g| Setting {
                continue_threshold: c,
                join_gap: g,
            })
        })
        .collect();
    let mut sets = BTreeMap::new();
    let mut pooled: Option<Vec<Row>> = None;
    for (name, set) in &files {
        eprintln!(
            "bench-detection --sweep: {name} ({} photos)",
            set.pairs.len()
        );
        let rows = sweep_set(segmenter, data, set, &settings, tiling)?;
        match &mut pooled {
            None => pooled = Some(rows.clone()),
            Some(p) => {
                for (p, r) in p.iter_mut().zip(&rows) {
                    p.tally.merge(&r.tally);
                    p.counts.merge(&r.counts);
                    p.pixels = p.tally.scores();
                }
            }
        }
        sets.insert(name.clone(), rows);
    }
    if files.len() > 1 {
        sets.insert("pooled".into(), pooled.unwrap_or_default());
    }
    let reported = segmenter
        .reported
        .iter()
        .find(|r| r.class == "crack")
        .ok_or_else(|| anyhow::anyhow!("no crack class"))?;
    Ok(Sweep {
        model: segmenter.name.clone(),
        version: segmenter.version.clone(),
        threshold: reported.threshold,
        min_area: segmenter.min_area,
        files: files_path.display().to_string(),
        sets,
    })
}

impl Sweep {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Crack hysteresis and joining sweep: {} ({})\n\nFiles: `{}`. Seed threshold {}, regions under {} px dropped before joining. \
             Scored on the union of the detection masks (what the service stores). A labelled crack is a component of the label dilated by 2 px; \
             a detection is on it when within 2 px. *per crack*: detections / labelled cracks; *pieces*: detections on a crack per crack found; \
             *split*: cracks found in 2 or more pieces; *merged*: detections on 2 or more cracks.\n",
            self.model, self.version, self.files, self.threshold, self.min_area
        );
        let show = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v}"));
        for (name, rows) in &self.sets {
            s += &format!(
                "\n## {name}\n\n| continue | join gap px | IoU | precision @ 2 px | recall @ 2 px | F1 @ 2 px | labelled | detections | per crack | pieces | found | split | merged | unlabelled |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
            );
            for r in rows {
                let c = &r.counts;
                s += &format!(
                    "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} | {:.2} | {:.2} | {} | {} | {} | {} |\n",
                    r.setting.continue_threshold.map_or("–".to_string(), |v| format!("{v:.2}")),
                    show(r.setting.join_gap),
                    r.pixels.iou,
                    r.pixels.precision_2px,
                    r.pixels.recall_2px,
                    r.pixels.f1_2px,
                    c.labelled,
                    c.detections,
                    c.per_labelled(),
                    c.pieces_per_found(),
                    c.found,
                    c.split,
                    c.merged,
                    c.unlabelled
                );
            }
        }
        s
    }
}

//! `trestle-lab bench-detection --sweep FILES`: the crack class's hysteresis (continue threshold)
//! and fragment joining (join gap, branch gap) swept on a labelled set, through the service's own Rust
//! path. Each photo's probabilities are computed once; every setting then finds its detections
//! as the service would ([`found_in`]) and is scored on what the service stores: the union of
//! the detection masks (pixels at 2 px tolerance) and how the detections fall on the labelled
//! cracks ([`CrackCounts`]). Each joining is also tried with the detections shorter than a
//! length dropped after it (`min_lengths`). Run it on validation files only: the settings are
//! chosen here.

mod folds;

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::labels::{read_label, union_of};
use crate::eval::{CrackCounts, PixelScores, PixelTally};
use crate::simulate::source::ListedSet;
pub use folds::{combine, Folds};
use trestle_vision::detect::{
    found_in, long_enough, read_upright, Found, Probabilities, Reported, Segmenter, Tiling,
};

/// The settings tried: continue thresholds (None: one threshold) × join gaps in px (None: no
/// joining) × branch gaps in px (None: ends join ends only; tried only with joining on).
pub const CONTINUE: [Option<f32>; 5] = [None, Some(0.5), Some(0.4), Some(0.3), Some(0.2)];
pub const GAPS: [Option<f64>; 7] = [
    None,
    Some(10.0),
    Some(20.0),
    Some(40.0),
    Some(80.0),
    Some(120.0),
    Some(160.0),
];
/// The branch gaps: the join gaps up to 120 px.
pub const BRANCH_GAPS: &[Option<f64>] = GAPS.split_at(6).0;
/// The shortest detection kept after joining, skeleton px (None: every one).
pub const MIN_LENGTHS: [Option<f64>; 4] = [None, Some(20.0), Some(40.0), Some(80.0)];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub continue_threshold: Option<f32>,
    pub join_gap: Option<f64>,
    pub branch_gap: Option<f64>,
    /// Sweeps before this setting existed have none: every detection kept.
    #[serde(default)]
    pub min_length: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    pub setting: Setting,
    pub pixels: PixelScores,
    pub counts: CrackCounts,
    #[serde(skip)]
    tally: PixelTally,
}

#[derive(Debug, Serialize, Deserialize)]
pub struct Sweep {
    pub model: String,
    pub version: String,
    pub threshold: f32,
    pub min_area: u64,
    pub files: String,
    /// Per set, one row per setting; then "pooled" over the sets.
    pub sets: BTreeMap<String, Vec<Row>>,
    /// The setting [`choose`] picks on the pooled rows (or the only set's).
    pub chosen: Option<Setting>,
}

/// How much F1 at 2 px a setting may give up against the sweep's best to be chosen.
pub const F1_GIVEN_UP: f64 = 0.005;
/// The most detections that may lie on two or more labelled cracks, as a share of all.
pub const MERGED_SHARE: f64 = 0.015;

/// The rule that picks the shipped setting: among settings whose F1 at 2 px is within
/// [`F1_GIVEN_UP`] of the best and whose merged detections are at most [`MERGED_SHARE`] of
/// all, the one with the fewest detections per labelled crack (ties: fewer merged, then the
/// earlier, simpler setting).
pub fn choose(rows: &[Row]) -> Option<&Row> {
    let best = rows
        .iter()
        .map(|r| r.pixels.f1_2px)
        .fold(f64::MIN, f64::max);
    rows.iter()
        .filter(|r| {
            r.pixels.f1_2px >= best - F1_GIVEN_UP
                && r.counts.merged as f64 <= MERGED_SHARE * r.counts.detections as f64
        })
        .min_by(|a, b| {
            a.counts
                .per_labelled()
                .total_cmp(&b.counts.per_labelled())
                .then(a.counts.merged.cmp(&b.counts.merged))
        })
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
                r.branch_gap = s.branch_gap;
                r.min_length = s.min_length;
            }
            r
        })
        .collect()
}

/// Scores every setting on one set's photos.
fn sweep_set(
    segmenter: &Segmenter,
    data: &Path,
    files: &ListedSet,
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
        // The settings that differ only in their shortest detection share one joining.
        let mut joined: Option<(Setting, Vec<Found>)> = None;
        for (k, s) in settings.iter().enumerate() {
            let base = Setting {
                min_length: None,
                ..s.clone()
            };
            let all = match joined {
                Some((ref b, ref all)) if *b == base => all,
                _ => {
                    let all = found_in(&one, &with(&reported, class, &base), segmenter.min_area)?;
                    &joined.insert((base, all)).1
                }
            };
            let found: Vec<&Found> = all
                .iter()
                .filter(|f| long_enough(f, s.min_length))
                .collect();
            tallies[k].add(&union_of(found.iter().copied(), w, h), &truth, w as usize);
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

/// Every setting swept, in order: continue × join gap × branch gap (with joining on only) ×
/// shortest length, the lengths of one joining next to each other (they share its detections).
pub fn settings() -> Vec<Setting> {
    CONTINUE
        .iter()
        .flat_map(|&c| GAPS.iter().map(move |&g| (c, g)))
        .flat_map(|(c, g)| {
            let branches: &[Option<f64>] = if g.is_some() { BRANCH_GAPS } else { &[None] };
            branches.iter().map(move |&b| (c, g, b))
        })
        .flat_map(|(c, g, b)| {
            MIN_LENGTHS.iter().map(move |&m| Setting {
                continue_threshold: c,
                join_gap: g,
                branch_gap: b,
                min_length: m,
            })
        })
        .collect()
}

pub fn run(
    segmenter: &Segmenter,
    data: &Path,
    files_path: &Path,
    tiling: Tiling,
) -> anyhow::Result<Sweep> {
    let files: BTreeMap<String, ListedSet> = serde_json::from_slice(&std::fs::read(files_path)?)?;
    let settings = settings();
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
    let pooled = pooled.unwrap_or_default();
    let chosen = choose(&pooled).map(|r| r.setting.clone());
    if files.len() > 1 {
        sets.insert("pooled".into(), pooled);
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
        chosen,
    })
}

impl Sweep {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Crack hysteresis and joining sweep: {} ({})\n\nFiles: `{}`. Seed threshold {}, regions under {} px dropped before joining. \
             Scored on the union of the detection masks (what the service stores). A labelled crack is a component of the label after a 7x7 dilation holding at least 30 labelled pixels (ARCHITECTURE.md); \
             a detection is on it when it touches that component. *per crack*: detections / labelled cracks; *pieces*: detections on a crack per crack found; \
             *split*: cracks found in 2 or more pieces; *merged*: detections on 2 or more cracks. \
             *branch gap*: an end that points at another fragment's skeleton this close joins it; \
             *shortest*: detections whose skeleton is shorter are dropped after joining (each set's table keeps every detection; the pooled one shows every shortest length).\n",
            self.model, self.version, self.files, self.threshold, self.min_area
        );
        s += &format!(
            "\nChosen on the pooled rows {}",
            describe(self.chosen.as_ref())
        );
        // Each set's rows that keep every detection; the pooled rows (or the only set's) whole.
        let whole = |name: &str| name == "pooled" || self.sets.len() == 1;
        for (name, rows) in &self.sets {
            let shown: Vec<Row> = rows
                .iter()
                .filter(|r| whole(name) || r.setting.min_length.is_none())
                .cloned()
                .collect();
            s += &format!("\n## {name}\n\n{}", table(&shown));
        }
        s
    }
}

fn show(v: Option<f64>) -> String {
    v.map_or("–".to_string(), |v| format!("{v}"))
}

fn show_continue(v: Option<f32>) -> String {
    v.map_or("–".to_string(), |v| format!("{v:.2}"))
}

/// The rule of [`choose`] and the setting it chose, for a report.
fn describe(chosen: Option<&Setting>) -> String {
    let rule = format!(
        "(`joining::choose`): F1 at 2 px within {F1_GIVEN_UP} of the best, merged at most {:.1} % of detections, then the fewest detections per labelled crack: ",
        MERGED_SHARE * 100.0
    );
    rule + &match chosen {
        Some(c) => format!(
            "continue {}, join gap {}, branch gap {}, shortest {}.\n",
            show_continue(c.continue_threshold),
            show(c.join_gap),
            show(c.branch_gap),
            show(c.min_length)
        ),
        None => "none.\n".to_string(),
    }
}

/// One markdown row per setting.
fn table(rows: &[Row]) -> String {
    let mut s = "| continue | join gap px | branch gap px | shortest px | IoU | precision @ 2 px | recall @ 2 px | F1 @ 2 px | labelled | detections | per crack | pieces | found | split | merged | unlabelled | photos missed |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n".to_string();
    for r in rows {
        let c = &r.counts;
        s += &format!(
            "| {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} | {:.2} | {:.2} | {} | {} | {} | {} | {} |\n",
            show_continue(r.setting.continue_threshold),
            show(r.setting.join_gap),
            show(r.setting.branch_gap),
            show(r.setting.min_length),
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
            c.unlabelled,
            c.photos_missed
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_joining_is_tried_with_every_shortest_length_and_old_sweeps_still_read() {
        let all = settings();
        assert_eq!(
            all.len(),
            CONTINUE.len() * (1 + 6 * BRANCH_GAPS.len()) * MIN_LENGTHS.len()
        );
        for four in all.chunks(MIN_LENGTHS.len()) {
            let lengths: Vec<Option<f64>> = four.iter().map(|s| s.min_length).collect();
            assert_eq!(lengths, MIN_LENGTHS);
            assert!(four
                .iter()
                .all(|s| (s.continue_threshold, s.join_gap, s.branch_gap)
                    == (
                        four[0].continue_threshold,
                        four[0].join_gap,
                        four[0].branch_gap
                    )));
        }
        // A sweep written before `min_length` existed reads as keeping every detection.
        let old: Setting =
            serde_json::from_str(r#"{"continue_threshold":0.3,"join_gap":40.0,"branch_gap":null}"#)
                .unwrap();
        assert_eq!(old.min_length, None);
        let shown = describe(Some(&Setting {
            min_length: Some(40.0),
            ..old
        }));
        assert!(
            shown.contains("join gap 40, branch gap –, shortest 40."),
            "{shown}"
        );
    }
}

//! `trestle-lab bench-detection --sweep FILES`: the crack class's hysteresis (continue threshold)
//! and fragment joining (join gap, branch gap) swept on a labelled set, through the service's own Rust
//! path. Each photo's probabilities are computed once; every setting then finds its detections
//! as the service would ([`found_in`]) and is scored on what the service stores: the union of
//! the detection masks (pixels at 2 px tolerance) and how the detections fall on the labelled
//! cracks ([`CrackCounts`]). Run it on validation files only: the settings are chosen here.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::labels::{read_label, union_of};
use crate::eval::{CrackCounts, PixelScores, PixelTally};
use crate::simulate::source::ListedSet;
use trestle_vision::detect::{found_in, read_upright, Probabilities, Reported, Segmenter, Tiling};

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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub continue_threshold: Option<f32>,
    pub join_gap: Option<f64>,
    pub branch_gap: Option<f64>,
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
        for (k, s) in settings.iter().enumerate() {
            let found = found_in(&one, &with(&reported, class, s), segmenter.min_area)?;
            tallies[k].add(&union_of(&found, w, h), &truth, w as usize);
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
    let files: BTreeMap<String, ListedSet> = serde_json::from_slice(&std::fs::read(files_path)?)?;
    let settings: Vec<Setting> = CONTINUE
        .iter()
        .flat_map(|&c| GAPS.iter().map(move |&g| (c, g)))
        .flat_map(|(c, g)| {
            let branches: &[Option<f64>] = if g.is_some() { BRANCH_GAPS } else { &[None] };
            branches.iter().map(move |&b| Setting {
                continue_threshold: c,
                join_gap: g,
                branch_gap: b,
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
             *branch gap*: an end that points at another fragment's skeleton this close joins it.\n",
            self.model, self.version, self.files, self.threshold, self.min_area
        );
        s += &format!(
            "\nChosen on the pooled rows {}",
            describe(self.chosen.as_ref())
        );
        for (name, rows) in &self.sets {
            s += &format!("\n## {name}\n\n{}", table(rows));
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
            "continue {}, join gap {}, branch gap {}.\n",
            show_continue(c.continue_threshold),
            show(c.join_gap),
            show(c.branch_gap)
        ),
        None => "none.\n".to_string(),
    }
}

/// One markdown row per setting.
fn table(rows: &[Row]) -> String {
    let mut s = "| continue | join gap px | branch gap px | IoU | precision @ 2 px | recall @ 2 px | F1 @ 2 px | labelled | detections | per crack | pieces | found | split | merged | unlabelled | photos missed |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n".to_string();
    for r in rows {
        let c = &r.counts;
        s += &format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} | {:.2} | {:.2} | {} | {} | {} | {} | {} |\n",
            show_continue(r.setting.continue_threshold),
            show(r.setting.join_gap),
            show(r.setting.branch_gap),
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

/// Sweeps of held-out folds (each fold's model on the photos it never saw; `--sweep` on
/// `crack_folds.py --held K`) combined as the crack recipe is: per setting, the pixel scores
/// averaged over the folds and the counts summed; then [`choose`] on the combined rows.
#[derive(Debug, Serialize)]
pub struct Folds {
    pub sweeps: Vec<String>,
    /// Each fold's model version and files.
    pub models: Vec<String>,
    pub files: Vec<String>,
    /// Per setting, over the folds.
    pub rows: Vec<Row>,
    /// Per setting (as `rows`), each fold's F1 at 2 px.
    pub f1_2px_per_fold: Vec<Vec<f64>>,
    pub chosen: Option<Setting>,
}

/// Combines the fold sweeps at `paths` (their pooled rows, or their only set's).
pub fn combine(paths: &[std::path::PathBuf]) -> anyhow::Result<Folds> {
    anyhow::ensure!(!paths.is_empty(), "no sweeps to combine");
    let sweeps = paths
        .iter()
        .map(|p| {
            let sweep: Sweep = serde_json::from_slice(&std::fs::read(p)?)
                .map_err(|e| anyhow::anyhow!("{}: not a sweep report: {e}", p.display()))?;
            Ok(sweep)
        })
        .collect::<anyhow::Result<Vec<Sweep>>>()?;
    let fold_rows = sweeps
        .iter()
        .zip(paths)
        .map(|(s, p)| match (s.sets.get("pooled"), s.sets.len()) {
            (Some(rows), _) => Ok(rows),
            (None, 1) => Ok(s.sets.values().next().expect("one set")),
            _ => anyhow::bail!("{}: several sets and no pooled rows", p.display()),
        })
        .collect::<anyhow::Result<Vec<&Vec<Row>>>>()?;
    let mut rows = Vec::new();
    let mut per_fold = Vec::new();
    for first in fold_rows[0] {
        let same = fold_rows
            .iter()
            .zip(paths)
            .map(|(fold, p)| {
                fold.iter()
                    .find(|r| r.setting == first.setting)
                    .ok_or_else(|| {
                        anyhow::anyhow!("{} lacks the setting {:?}", p.display(), first.setting)
                    })
            })
            .collect::<anyhow::Result<Vec<&Row>>>()?;
        let n = same.len() as f64;
        let mean = |f: fn(&PixelScores) -> f64| same.iter().map(|r| f(&r.pixels)).sum::<f64>() / n;
        let mut counts = CrackCounts::default();
        for r in &same {
            counts.merge(&r.counts);
        }
        rows.push(Row {
            setting: first.setting.clone(),
            pixels: PixelScores {
                iou: mean(|p| p.iou),
                accuracy: mean(|p| p.accuracy),
                pixel_accuracy: mean(|p| p.pixel_accuracy),
                precision_2px: mean(|p| p.precision_2px),
                recall_2px: mean(|p| p.recall_2px),
                f1_2px: mean(|p| p.f1_2px),
            },
            counts,
            tally: PixelTally::default(),
        });
        per_fold.push(same.iter().map(|r| r.pixels.f1_2px).collect());
    }
    let chosen = choose(&rows).map(|r| r.setting.clone());
    Ok(Folds {
        sweeps: paths.iter().map(|p| p.display().to_string()).collect(),
        models: sweeps.iter().map(|s| s.version.clone()).collect(),
        files: sweeps.iter().map(|s| s.files.clone()).collect(),
        rows,
        f1_2px_per_fold: per_fold,
        chosen,
    })
}

impl Folds {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "# Crack hysteresis and joining over held-out folds\n\nSweeps: {}. Each is one fold's model (versions {}) on the photos it never saw. \
             Per setting, the pixel scores are averaged over the folds and the counts summed; columns as in a single sweep's report.\n\n\
             Chosen {}",
            self.sweeps.iter().map(|p| format!("`{p}`")).collect::<Vec<_>>().join(", "),
            self.models.iter().map(|v| format!("`{}`", &v[..v.len().min(12)])).collect::<Vec<_>>().join(", "),
            describe(self.chosen.as_ref())
        );
        s += &format!("\n{}", table(&self.rows));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(join_gap: Option<f64>, f1: f64, detections: usize, merged: usize) -> Row {
        Row {
            setting: Setting {
                continue_threshold: None,
                join_gap,
                branch_gap: None,
            },
            pixels: PixelScores {
                iou: f1 / 2.0,
                accuracy: 0.9,
                pixel_accuracy: 0.9,
                precision_2px: f1,
                recall_2px: f1,
                f1_2px: f1,
            },
            counts: CrackCounts {
                labelled: 10,
                detections,
                merged,
                ..CrackCounts::default()
            },
            tally: PixelTally::default(),
        }
    }

    fn write(dir: &Path, name: &str, rows: Vec<Row>) -> std::path::PathBuf {
        let sweep = Sweep {
            model: "crack-seg".into(),
            version: format!("{name}-version"),
            threshold: 0.6,
            min_area: 30,
            files: format!("{name}.json"),
            sets: BTreeMap::from([("pooled".to_string(), rows)]),
            chosen: None,
        };
        let path = dir.join(format!("{name}.json"));
        std::fs::write(&path, serde_json::to_vec(&sweep).unwrap()).unwrap();
        path
    }

    #[test]
    fn folds_average_f1_sum_counts_and_choose_over_both() {
        let dir = tempfile::tempdir().unwrap();
        // Fold a alone would take the 40 px join (fewest per crack, merges within the cap);
        // fold b's merges put it over the cap when summed, so the 10 px join is chosen.
        let a = write(
            dir.path(),
            "a",
            vec![
                row(None, 0.70, 30, 0),
                row(Some(10.0), 0.72, 20, 0),
                row(Some(40.0), 0.72, 12, 0),
            ],
        );
        let b = write(
            dir.path(),
            "b",
            vec![
                row(None, 0.60, 30, 0),
                row(Some(10.0), 0.625, 20, 0),
                row(Some(40.0), 0.63, 12, 3),
            ],
        );
        let alone = combine(std::slice::from_ref(&a)).unwrap();
        assert_eq!(alone.chosen.as_ref().unwrap().join_gap, Some(40.0));
        let both = combine(&[a, b]).unwrap();
        let joined = &both.rows[2];
        assert!((joined.pixels.f1_2px - 0.675).abs() < 1e-9);
        assert_eq!((joined.counts.detections, joined.counts.merged), (24, 3));
        assert_eq!(joined.counts.labelled, 20);
        assert_eq!(both.f1_2px_per_fold[2], vec![0.72, 0.63]);
        assert_eq!(both.chosen.as_ref().unwrap().join_gap, Some(10.0));
        assert_eq!(both.models, vec!["a-version", "b-version"]);
        assert!(both.markdown().contains("join gap 10"));
    }

    #[test]
    fn a_fold_without_a_setting_or_not_a_sweep_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let a = write(
            dir.path(),
            "a",
            vec![row(None, 0.7, 3, 0), row(Some(10.0), 0.7, 2, 0)],
        );
        let b = write(dir.path(), "b", vec![row(None, 0.7, 3, 0)]);
        let err = combine(&[a.clone(), b]).unwrap_err().to_string();
        assert!(err.contains("lacks the setting"), "{err}");
        let junk = dir.path().join("junk.json");
        std::fs::write(&junk, b"{\"rows\": []}").unwrap();
        let err = combine(&[a, junk]).unwrap_err().to_string();
        assert!(err.contains("not a sweep report"), "{err}");
    }
}

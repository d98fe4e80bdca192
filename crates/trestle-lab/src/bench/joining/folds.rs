//! Fold sweeps combined: each held-out fold's `--sweep` report, one per fold's model, joined
//! into one table as the crack recipe is scored, and the setting chosen over all of them.

use serde::Serialize;

use super::{choose, describe, table, Row, Setting, Sweep};
use crate::eval::{CrackCounts, PixelScores, PixelTally};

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
    use std::collections::BTreeMap;
    use std::path::Path;

    use super::*;

    fn row(join_gap: Option<f64>, f1: f64, detections: usize, merged: usize) -> Row {
        Row {
            setting: Setting {
                continue_threshold: None,
                join_gap,
                branch_gap: None,
                min_length: None,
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

//! The bench's report: each variant's scores and timings as markdown, with the spread over runs.

use super::*;

impl VariantResult {
    /// The label, with the run where a variant ran more than once.
    fn name(&self, runs: usize) -> String {
        if runs > 1 {
            format!("{} (run {})", self.label, self.run)
        } else {
            self.label.clone()
        }
    }
}

/// "median [min–max]" of some figures, with `digits` decimals.
pub(crate) fn spread_of(mut values: Vec<f64>, digits: usize) -> String {
    if values.is_empty() {
        return "–".into();
    }
    values.sort_by(f64::total_cmp);
    let median = percentile(&values, 0.5);
    format!(
        "{median:.digits$} [{:.digits$}–{:.digits$}]",
        values[0],
        values[values.len() - 1]
    )
}

/// The score, where there was something to score (some truth or some prediction).
pub(crate) fn scored(score: Option<crate::eval::Score>) -> Option<crate::eval::Score> {
    score.filter(|s| s.truth > 0 || s.predicted > 0)
}

/// "P / R", or "–" where there was nothing to score.
pub(crate) fn pr(score: Option<crate::eval::Score>) -> String {
    match scored(score) {
        Some(s) => format!("{:.3} / {:.3}", s.precision, s.recall),
        None => "–".to_string(),
    }
}

impl BenchResult {
    /// Each variant's median and range over its runs.
    fn spread(&self) -> String {
        let mut out = String::from("\nMedian [min–max] over the runs of each variant:\n\n| variant | runs | wall s | pairs matched | verified | pairwise recall | chain P | chain R | retrieval precision | retrieval recall |\n|---|---|---|---|---|---|---|---|---|---|\n");
        let mut labels: Vec<&str> = Vec::new();
        for v in &self.variants {
            if !labels.contains(&v.label.as_str()) {
                labels.push(&v.label);
            }
        }
        for label in labels {
            let runs: Vec<&VariantResult> =
                self.variants.iter().filter(|v| v.label == label).collect();
            let of = |f: &dyn Fn(&VariantResult) -> Option<f64>, digits: usize| {
                spread_of(runs.iter().filter_map(|v| f(v)).collect(), digits)
            };
            out.push_str(&format!(
                "| {label} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                runs.len(),
                of(&|v| Some(v.wall_s), 1),
                of(&|v| Some(v.pairs_matched as f64), 0),
                of(&|v| Some(v.pairs_verified as f64), 0),
                of(&|v| scored(v.report.pairwise).map(|s| s.recall), 3),
                of(&|v| scored(Some(v.report.chains)).map(|s| s.precision), 3),
                of(&|v| scored(Some(v.report.chains)).map(|s| s.recall), 3),
                of(&|v| scored(v.report.retrieval).map(|s| s.precision), 3),
                of(&|v| scored(v.report.retrieval).map(|s| s.recall), 3),
            ));
        }
        out
    }

    pub fn markdown(&self) -> String {
        let mut out = format!(
            "# Bench: {}\n\nMachine: {}; peak RSS of the bench process {:.0} MiB. Detections: {}.\n\n",
            self.input,
            self.machine,
            self.peak_rss_mib,
            match self.detection {
                Detections::Truth => "the truth's, imported",
                Detections::Model => "the bundled models' own (the truth only scores them)",
            }
        );
        out.push_str("| variant | photos | wall s | photos/min | pairs matched (of exhaustive) | verified | pairwise P/R | chain P/R | retrieval P/R |\n|---|---|---|---|---|---|---|---|---|\n");
        let runs = self.variants.iter().map(|v| v.run).max().unwrap_or(1);
        for v in &self.variants {
            let pw = pr(v.report.pairwise);
            let rt = pr(v.report.retrieval);
            let chains = pr(Some(v.report.chains));
            out.push_str(&format!(
                "| {} | {} | {:.1} | {:.1} | {} ({}) | {} | {} | {} | {} |\n",
                v.name(runs),
                v.photos,
                v.wall_s,
                v.photos_per_minute,
                v.pairs_matched,
                v.exhaustive_pairs,
                v.pairs_verified,
                pw,
                chains,
                rt
            ));
        }
        if runs > 1 {
            out.push_str(&self.spread());
        }
        // Where the tasks ran, and whether the chains came out the same: the chains' digest
        // is equal where two runs joined the same detections.
        out.push_str("\n## Tasks and chains\n\n| variant | worker processes | workers killed | tasks | tasks/min | chains digest |\n|---|---|---|---|---|---|\n");
        for v in &self.variants {
            out.push_str(&format!(
                "| {} | {} | {} | {} | {:.1} | `{}` |\n",
                v.name(runs),
                if v.worker_processes == 0 {
                    "none (the bench's own process)".to_string()
                } else {
                    v.worker_processes.to_string()
                },
                v.kills,
                v.tasks,
                v.tasks_per_minute,
                v.chains_digest
            ));
        }
        // What the detections scored against the truth, per class (with the truth imported
        // these are 1.000 by construction, so only the models' are shown).
        if self.detection == Detections::Model {
            out.push_str("\n## Detections against the truth\n\n| variant | class | pixel IoU | instances P/R | F1 |\n|---|---|---|---|---|\n");
            for v in &self.variants {
                for (class, c) in &v.report.detection {
                    out.push_str(&format!(
                        "| {} | {class} | {:.3} | {} | {:.3} |\n",
                        v.name(runs),
                        c.iou,
                        pr(Some(c.instances)),
                        c.f1
                    ));
                }
            }
        }
        if let Some(c) = &self.colmap {
            let rt = pr(c.retrieval);
            out.push_str(&format!(
                "\n## Peer: {}\n\nCPU SIFT (max_num_features {}, long side {} px; {:.0} keypoints kept per photo), exhaustive matching with its own geometric verification (a pair counts at {} inliers or more), {} threads. Wall seconds, and CPU seconds (user + system, all threads).\n\n| photos | extract s (CPU) | match s (CPU) | total s (CPU) | pairs matched | verified | retrieval P/R |\n|---|---|---|---|---|---|---|\n| {} | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.1} ({:.1}) | {} | {} | {} |\n",
                c.version,
                c.max_features,
                c.max_image_size,
                c.mean_keypoints,
                c.min_inliers,
                trestle_core::machine::cores(),
                c.photos,
                c.extract.wall_s,
                c.extract.cpu_s,
                c.matching.wall_s,
                c.matching.cpu_s,
                c.extract.wall_s + c.matching.wall_s,
                c.extract.cpu_s + c.matching.cpu_s,
                c.pairs_matched,
                c.pairs_verified,
                rt
            ));
        }
        for v in self.variants.iter().filter_map(|v| v.load.as_ref()) {
            out.push('\n');
            out.push_str(&v.markdown());
        }
        for v in &self.variants {
            out.push_str(&format!("\n## {}\n\n| stage | tasks | median ms | p95 ms | total s |\n|---|---|---|---|---|\n", v.name(runs)));
            for s in &v.stages {
                out.push_str(&format!(
                    "| {} | {} | {:.0} | {:.0} | {:.1} |\n",
                    s.kind, s.tasks, s.median_ms, s.p95_ms, s.total_s
                ));
            }
            out.push('\n');
            out.push_str(&v.report.table());
        }
        out
    }
}

/// Prints a bench report and, with `--out`, writes it and its figures (a .json beside it).
pub fn write_report(
    markdown: &str,
    figures: &impl serde::Serialize,
    out: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    print!("{markdown}");
    if let Some(out) = out {
        std::fs::write(out, markdown)?;
        std::fs::write(
            out.with_extension("json"),
            serde_json::to_string_pretty(figures)?,
        )?;
    }
    Ok(())
}

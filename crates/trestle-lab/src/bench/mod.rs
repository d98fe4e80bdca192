//! `trestle-lab bench`: the real service end to end on a simulated survey. It uploads the photos,
//! imports the truth detections (so matching is measured alone) or lets the bundled detection
//! models find them (`--detection model`, as an inspector's survey would), waits for every task,
//! exports and evaluates; it reports per-stage task timings, throughput, pairs matched, peak
//! memory and the scores, as markdown and JSON.

pub mod cameras;
mod client;
pub mod colmap;
pub mod detection;
pub mod inputs;
pub mod joining;
pub mod labels;
pub mod load;
pub mod pairs;
pub mod processes;
mod report;
pub mod variants;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;
use serde_json::{json, Value};

use crate::eval::{evaluate, OverlapTruth, Report};
pub use client::*;
pub use report::write_report;
use trestle::config::Config;
use trestle::Service;
use trestle_core::coco::CocoFile;

/// A bench input's `photos/` folder under `out`, emptied.
pub(crate) fn fresh_photos_dir(out: &Path) -> std::io::Result<PathBuf> {
    let dir = out.join("photos");
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// Writes a bench input of real photos as `trestle-lab simulate` would: truth.json, overlaps.json
/// and surveys.json with one survey holding every photo of `truth`.
pub(crate) fn write_input(
    out: &Path,
    truth: &CocoFile,
    overlaps: &OverlapTruth,
    mode: &str,
    (name, captured_on, source): (&str, &str, &str),
) -> anyhow::Result<()> {
    let plan = json!({
        "mode": mode,
        "surveys": [{
            "name": name,
            "captured_on": captured_on,
            "source": source,
            "photos": truth.images.iter().map(|i| i.file_name.clone()).collect::<Vec<_>>(),
        }],
    });
    std::fs::write(out.join("truth.json"), serde_json::to_vec(truth)?)?;
    std::fs::write(out.join("overlaps.json"), serde_json::to_vec(overlaps)?)?;
    std::fs::write(out.join("surveys.json"), serde_json::to_vec(&plan)?)?;
    Ok(())
}

/// Where a bench survey's detections come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Detections {
    /// Imported from the truth: matching and chaining are measured alone.
    Truth,
    /// The bundled detection models, run on every photo (surveys with `detection: model`).
    Model,
}

#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// A folder written by `trestle-lab simulate`.
    pub input: PathBuf,
    /// Scratch space for the service's data (wiped first).
    pub work: PathBuf,
    /// Variants to run, each on a fresh service: (label, config edit).
    pub variants: Vec<(String, Config)>,
    /// Truth imported, or the models' own detections.
    pub detection: Detections,
    /// Each variant is run this many times, in turn.
    pub runs: usize,
    /// Also run COLMAP on the same photos, with the feature budget of this config.
    pub colmap: Option<Config>,
    /// For the variant named `load`: wrk on the read endpoints while the survey processes.
    pub load: load::LoadOptions,
    /// For the variants run as processes on PostgreSQL and a bucket (`postgres`, ...).
    pub shared: processes::Shared,
}

#[derive(Debug, Serialize)]
pub struct StageTiming {
    pub kind: String,
    pub tasks: usize,
    pub median_ms: f64,
    pub p95_ms: f64,
    pub total_s: f64,
}

#[derive(Debug, Serialize)]
pub struct VariantResult {
    pub label: String,
    /// Which run of the variant (1, 2, ...).
    pub run: usize,
    pub photos: usize,
    pub wall_s: f64,
    pub photos_per_minute: f64,
    pub pairs_matched: i64,
    pub pairs_verified: i64,
    pub exhaustive_pairs: i64,
    pub stages: Vec<StageTiming>,
    /// Tasks that succeeded, and per minute of wall time.
    pub tasks: i64,
    pub tasks_per_minute: f64,
    /// SHA-256 of the chains as sets of (photo, box) members: equal across runs that chained
    /// the same defects, whatever their ids.
    pub chains_digest: String,
    /// Worker processes, and how many times one was killed during the run (distributed
    /// variants; 0 processes is the bench's own process).
    pub worker_processes: usize,
    pub kills: usize,
    pub report: Report,
    /// The `load` variant only.
    pub load: Option<load::LoadResult>,
}

#[derive(Debug, Serialize)]
pub struct BenchResult {
    pub input: String,
    pub detection: Detections,
    pub machine: String,
    pub peak_rss_mib: f64,
    pub variants: Vec<VariantResult>,
    pub colmap: Option<colmap::ColmapResult>,
}

impl BenchResult {
    /// Requests that failed under the `load` variant's wrk, over all its runs.
    pub fn load_errors(&self) -> u64 {
        self.variants
            .iter()
            .filter_map(|v| v.load.as_ref())
            .map(|l| l.errors.total())
            .sum()
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

pub(crate) fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

#[allow(clippy::too_many_arguments)]
async fn run_variant(
    input: &Path,
    work: &Path,
    label: &str,
    run: usize,
    mut config: Config,
    load: Option<load::LoadOptions>,
    detection: Detections,
    shared: &processes::Shared,
) -> anyhow::Result<VariantResult> {
    let data = work.join(label);
    if data.exists() {
        std::fs::remove_dir_all(&data)?;
    }
    config.data_dir = data.join("api");
    config.rate_limit.per_second = 0.0;
    let spec = processes::Spec::of(label);
    config = shared.prepare(config, label, run).await?;
    let running = serve(config.clone()).await?;
    let mut workers = match spec {
        Some(spec) => Some(processes::Workers::start(spec, &config, shared, &data)?),
        None => None,
    };
    let truth: CocoFile = serde_json::from_slice(&std::fs::read(input.join("truth.json"))?)?;
    let started = Instant::now();
    let name = format!("bench {label}");
    let (finished, done) = tokio::sync::watch::channel(false);
    let processing = async {
        let processed = process(&running.client, input, &name, &truth, detection).await;
        let _ = finished.send(true);
        processed
    };
    let killing = async {
        match workers.as_mut() {
            Some(w) => w.keep_killing(Duration::from_secs(5), &done).await,
            None => Ok(()),
        }
    };
    let (asset, photos, load) = match load {
        Some(opts) => {
            let (processed, loaded, killed) =
                tokio::join!(processing, load::run(&running.client, work, opts), killing);
            killed?;
            let (asset, photos) = processed?;
            (asset, photos, Some(loaded?))
        }
        None => {
            let (processed, killed) = tokio::join!(processing, killing);
            killed?;
            let (asset, photos) = processed?;
            (asset, photos, None)
        }
    };
    let wall = started.elapsed().as_secs_f64();
    let report = score(&running.client, asset, input, &truth).await?;
    let service = &running.service;
    let pool = service.state.app.db.sqlite();
    let rows: Vec<(String, i64)> = sqlx::query_as("SELECT kind, finished_at - started_at FROM tasks WHERE asset_id = ? AND status = 'succeeded' AND started_at IS NOT NULL")
        .bind(asset)
        .fetch_all(pool)
        .await?;
    let mut stages = Vec::new();
    use trestle_core::TaskKind;
    for kind in [
        TaskKind::Ingest,
        TaskKind::Detect,
        TaskKind::Index,
        TaskKind::Match,
        TaskKind::MatchPairs,
        TaskKind::Chains,
        TaskKind::CloseGraph,
    ]
    .map(TaskKind::as_str)
    {
        let mut ms: Vec<f64> = rows
            .iter()
            .filter(|(k, _)| k == kind)
            .map(|(_, d)| *d as f64)
            .collect();
        ms.sort_by(f64::total_cmp);
        stages.push(StageTiming {
            kind: kind.into(),
            tasks: ms.len(),
            median_ms: percentile(&ms, 0.5),
            p95_ms: percentile(&ms, 0.95),
            // An empty sum is -0.0; adding 0.0 prints it as 0.0.
            total_s: ms.iter().sum::<f64>() / 1000.0 + 0.0,
        });
    }
    let pairs_matched: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM overlaps WHERE asset_id = ?")
        .bind(asset)
        .fetch_one(pool)
        .await?;
    let pairs_verified: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM overlaps WHERE asset_id = ? AND verified = 1")
            .bind(asset)
            .fetch_one(pool)
            .await?;
    let tasks: i64 = sqlx::query_scalar(
        "SELECT COUNT(*) FROM tasks WHERE asset_id = ? AND status = 'succeeded'",
    )
    .bind(asset)
    .fetch_one(pool)
    .await?;
    let chains_digest = chains_digest(&running.client, asset).await?;
    let (worker_processes, kills) = workers
        .as_ref()
        .map_or((0, 0), |w| (spec.map_or(0, |s| s.workers), w.kills));
    if let Some(w) = workers {
        w.stop();
    }
    running.stop().await;
    let n = photos as i64;
    Ok(VariantResult {
        label: label.to_string(),
        run,
        photos,
        wall_s: wall,
        photos_per_minute: photos as f64 / wall * 60.0,
        pairs_matched,
        pairs_verified,
        exhaustive_pairs: n * (n - 1) / 2,
        stages,
        tasks,
        tasks_per_minute: tasks as f64 / wall * 60.0,
        chains_digest,
        worker_processes,
        kills,
        report,
        load,
    })
}

/// `trestle-lab demo`: one simulated survey through the service on `config.data_dir` (kept, so the
/// viewer shows it afterwards): the asset id and its scores.
pub async fn demo(input: &Path, config: Config) -> anyhow::Result<(i64, Report)> {
    let running = serve(config).await?;
    let truth: CocoFile = serde_json::from_slice(&std::fs::read(input.join("truth.json"))?)?;
    let name = format!("demo {}", chrono::Utc::now().format("%Y-%m-%d %H:%M"));
    let (asset, _) = process(&running.client, input, &name, &truth, Detections::Truth).await?;
    let report = score(&running.client, asset, input, &truth).await?;
    running.stop().await;
    Ok((asset, report))
}

pub async fn run(opts: &BenchOptions) -> anyhow::Result<BenchResult> {
    std::fs::create_dir_all(&opts.work)?;
    let mut variants = Vec::new();
    for run in 1..=opts.runs.max(1) {
        for (label, config) in &opts.variants {
            eprintln!("bench: running {label} (run {run} of {})", opts.runs.max(1));
            let load = (label == "load").then_some(opts.load);
            let result = run_variant(
                &opts.input,
                &opts.work,
                label,
                run,
                config.clone(),
                load,
                opts.detection,
                &opts.shared,
            )
            .await?;
            variants.push(result);
        }
    }
    let peak = peak_rss_mib();
    let colmap = match &opts.colmap {
        Some(config) => {
            eprintln!("bench: running COLMAP");
            Some(
                colmap::run(
                    &opts.input,
                    &opts.work,
                    config.matching.features.max_features,
                    config.matching.features.max_side,
                    config.matching.verify.min_inliers as i64,
                )
                .await?,
            )
        }
        None => None,
    };
    Ok(BenchResult {
        input: opts.input.display().to_string(),
        detection: opts.detection,
        machine: format!(
            "{} cores, {}",
            trestle_core::machine::cores(),
            trestle_core::machine::cpu_model()
        ),
        peak_rss_mib: peak,
        variants,
        colmap,
    })
}

/// SHA-256 of the asset's chains, each as the sorted set of its members' (photo, box), the
/// chains sorted: the same for two runs that joined the same detections, whatever their ids.
async fn chains_digest(client: &Client, asset: i64) -> anyhow::Result<String> {
    use sha2::Digest;
    let export: CocoFile =
        serde_json::from_value(client.get(&format!("/v1/assets/{asset}/export")).await?)?;
    let names: std::collections::HashMap<i64, &str> = export
        .images
        .iter()
        .map(|i| (i.id, i.file_name.as_str()))
        .collect();
    let mut chains: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for a in &export.annotations {
        let Some(defect) = &a.defect_id else { continue };
        chains.entry(defect.to_string()).or_default().push(format!(
            "{} {:?}",
            names.get(&a.image_id).copied().unwrap_or_default(),
            a.bbox
        ));
    }
    let mut sets: Vec<Vec<String>> = chains
        .into_values()
        .map(|mut m| {
            m.sort();
            m
        })
        .collect();
    sets.sort();
    let digest = sha2::Sha256::digest(serde_json::to_vec(&sets)?);
    Ok(digest.iter().take(8).map(|b| format!("{b:02x}")).collect())
}

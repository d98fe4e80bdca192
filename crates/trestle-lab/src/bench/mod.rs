//! `trestle-lab bench`: the real service end to end on a simulated survey. It uploads the photos,
//! imports the truth detections (so matching is measured alone) or lets the bundled detection
//! models find them (`--detection model`, as an inspector's survey would), waits for every task,
//! exports and evaluates; it reports per-stage task timings, throughput, pairs matched, peak
//! memory and the scores, as markdown and JSON.

pub mod cameras;
pub mod colmap;
pub mod detection;
pub mod joining;
pub mod labels;
pub mod load;
pub mod pairs;
pub mod variants;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;
use serde_json::{json, Value};

use crate::eval::{evaluate, OverlapTruth, Report};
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

/// A multipart/form-data body of `file` parts, as the upload endpoint takes them, and its
/// boundary (random, so a photo's bytes cannot contain it by chance). The tests post with it too.
pub fn multipart<N: AsRef<str>, B: AsRef<[u8]>>(files: &[(N, B)]) -> (String, Vec<u8>) {
    let boundary = format!("trestle-bench-{}", uuid::Uuid::new_v4().simple());
    let mut body = Vec::new();
    for (name, bytes) in files {
        let name = name.as_ref();
        body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes());
        body.extend_from_slice(bytes.as_ref());
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (boundary, body)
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

struct Client {
    http: reqwest::Client,
    base: String,
    key: String,
}

impl Client {
    async fn send(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> anyhow::Result<Value> {
        let mut req = self
            .http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.key);
        if let Some(b) = body {
            req = req.json(&b);
        }
        let r = req.send().await?;
        let status = r.status();
        let v: Value = r.json().await?;
        anyhow::ensure!(status.is_success(), "{path}: {status} {v}");
        Ok(v)
    }

    async fn get(&self, path: &str) -> anyhow::Result<Value> {
        self.send(reqwest::Method::GET, path, None).await
    }

    /// Creates a resource (an asset, a survey) and returns its id.
    async fn create(&self, path: &str, body: Value) -> anyhow::Result<i64> {
        let created = self.send(reqwest::Method::POST, path, Some(body)).await?;
        created["id"]
            .as_i64()
            .ok_or_else(|| anyhow::anyhow!("{path}: no id in {created}"))
    }

    /// Posts the photos to the survey as one multipart upload; the caller reads the answer.
    async fn upload(
        &self,
        survey: i64,
        files: &[(String, Vec<u8>)],
    ) -> reqwest::Result<reqwest::Response> {
        let (boundary, body) = multipart(files);
        self.http
            .post(format!("{}/v1/surveys/{survey}/images", self.base))
            .bearer_auth(&self.key)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
    }

    /// The asset's tasks not finished yet.
    async fn tasks_pending(&self, asset: i64) -> anyhow::Result<i64> {
        let p = self.get(&format!("/v1/assets/{asset}/progress")).await?;
        Ok(p["tasks_pending"].as_i64().unwrap_or(0))
    }
}

/// The service running in process on 127.0.0.1, with a client holding its admin key.
struct Running {
    service: Service,
    server: tokio::task::JoinHandle<std::io::Result<()>>,
    client: Client,
}

async fn serve(config: Config) -> anyhow::Result<Running> {
    let key_file = config.data_dir.join("admin.key");
    let service = Service::start(config).await?;
    let key = match service.new_admin_key.clone() {
        Some(k) => k,
        None => std::fs::read_to_string(&key_file)
            .map_err(|e| {
                anyhow::anyhow!(
                    "{}: {e} (the admin key of this data dir)",
                    key_file.display()
                )
            })?
            .trim()
            .to_string(),
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let base = format!("http://{}", listener.local_addr()?);
    let app = service.router();
    let server = tokio::spawn(async move { axum::serve(listener, app).await });
    let client = Client {
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(600))
            .build()?,
        base,
        key,
    };
    Ok(Running {
        service,
        server,
        client,
    })
}

impl Running {
    async fn stop(self) {
        self.server.abort();
        self.service.workers.shutdown().await;
    }
}

/// Uploads a simulated survey (each of its surveys) into a new asset named `name`, imports the
/// truth detections (or, with [`Detections::Model`], lets the models detect) and waits for
/// every task: the asset id and the photos uploaded.
async fn process(
    client: &Client,
    input: &Path,
    name: &str,
    truth: &CocoFile,
    detection: Detections,
) -> anyhow::Result<(i64, usize)> {
    let plan: Value = serde_json::from_slice(&std::fs::read(input.join("surveys.json"))?)?;
    let asset = client.create("/v1/assets", json!({"name": name})).await?;
    let mut photos = 0;
    for survey in plan["surveys"].as_array().into_iter().flatten() {
        let source = match detection {
            Detections::Truth => "external",
            Detections::Model => "model",
        };
        let body = json!({"name": survey["name"], "captured_on": survey["captured_on"], "source": survey["source"], "detection": source});
        let id = client
            .create(&format!("/v1/assets/{asset}/surveys"), body)
            .await?;
        let names: Vec<String> = survey["photos"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|n| n.as_str().map(str::to_string))
            .collect();
        for batch in names.chunks(10) {
            let files: Vec<(String, Vec<u8>)> = batch
                .iter()
                .map(|n| Ok((n.clone(), std::fs::read(input.join("photos").join(n))?)))
                .collect::<std::io::Result<_>>()?;
            let r = client.upload(id, &files).await?;
            anyhow::ensure!(r.status().is_success(), "upload: {}", r.status());
            photos += files.len();
        }
        if detection == Detections::Model {
            continue;
        }
        // This survey's share of the truth, as an import.
        let mine: std::collections::HashSet<&str> = names.iter().map(String::as_str).collect();
        let images: Vec<_> = truth
            .images
            .iter()
            .filter(|i| mine.contains(i.file_name.as_str()))
            .cloned()
            .collect();
        let ids: std::collections::HashSet<i64> = images.iter().map(|i| i.id).collect();
        let import = CocoFile {
            images,
            categories: truth.categories.clone(),
            annotations: truth
                .annotations
                .iter()
                .filter(|a| ids.contains(&a.image_id))
                .cloned()
                .collect(),
            ..CocoFile::default()
        };
        client
            .send(
                reqwest::Method::POST,
                &format!("/v1/surveys/{id}/detections"),
                Some(serde_json::to_value(&import)?),
            )
            .await?;
    }
    loop {
        if client.tasks_pending(asset).await? == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    Ok((asset, photos))
}

/// The asset's export scored against the truth.
async fn score(
    client: &Client,
    asset: i64,
    input: &Path,
    truth: &CocoFile,
) -> anyhow::Result<Report> {
    let export: CocoFile = serde_json::from_value(
        client
            .send(
                reqwest::Method::GET,
                &format!("/v1/assets/{asset}/export"),
                None,
            )
            .await?,
    )?;
    let overlaps: Option<OverlapTruth> = std::fs::read(input.join("overlaps.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    Ok(evaluate(truth, &export, overlaps.as_ref())?)
}

async fn run_variant(
    input: &Path,
    work: &Path,
    label: &str,
    mut config: Config,
    load: Option<load::LoadOptions>,
    detection: Detections,
) -> anyhow::Result<VariantResult> {
    let data = work.join(label);
    if data.exists() {
        std::fs::remove_dir_all(&data)?;
    }
    config.data_dir = data;
    config.rate_limit.per_second = 0.0;
    let running = serve(config).await?;
    let truth: CocoFile = serde_json::from_slice(&std::fs::read(input.join("truth.json"))?)?;
    let started = Instant::now();
    let name = format!("bench {label}");
    let processing = process(&running.client, input, &name, &truth, detection);
    let (asset, photos, load) = match load {
        Some(opts) => {
            let (processed, loaded) =
                tokio::join!(processing, load::run(&running.client, work, opts));
            let (asset, photos) = processed?;
            (asset, photos, Some(loaded?))
        }
        None => {
            let (asset, photos) = processing.await?;
            (asset, photos, None)
        }
    };
    let wall = started.elapsed().as_secs_f64();
    let report = score(&running.client, asset, input, &truth).await?;
    let service = &running.service;
    let pool = &service.state.queue.pool;
    let rows: Vec<(String, i64)> = sqlx::query_as("SELECT kind, finished_at - started_at FROM tasks WHERE asset_id = ? AND status = 'succeeded' AND started_at IS NOT NULL")
        .bind(asset)
        .fetch_all(pool)
        .await?;
    let mut stages = Vec::new();
    for kind in [
        "ingest",
        "detect",
        "index",
        "match",
        "match_pairs",
        "chains",
    ] {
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
    running.stop().await;
    let n = photos as i64;
    Ok(VariantResult {
        label: label.to_string(),
        run: 1,
        photos,
        wall_s: wall,
        photos_per_minute: photos as f64 / wall * 60.0,
        pairs_matched,
        pairs_verified,
        exhaustive_pairs: n * (n - 1) / 2,
        stages,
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
            let mut result = run_variant(
                &opts.input,
                &opts.work,
                label,
                config.clone(),
                load,
                opts.detection,
            )
            .await?;
            result.run = run;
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
                    config.matching.max_features,
                    config.matching.max_side,
                    config.matching.min_inliers as i64,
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
fn spread_of(mut values: Vec<f64>, digits: usize) -> String {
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
fn scored(score: Option<crate::eval::Score>) -> Option<crate::eval::Score> {
    score.filter(|s| s.truth > 0 || s.predicted > 0)
}

/// "P / R", or "–" where there was nothing to score.
fn pr(score: Option<crate::eval::Score>) -> String {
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

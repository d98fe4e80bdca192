//! The `load` variant of `trestle-lab bench`: while the survey is processing, wrk (Debian's `wrk`)
//! drives the read endpoints integrators and the viewer poll (chains, images, tasks, progress,
//! detections) for a fixed time at a fixed number of connections. It reports requests, errors
//! of every kind and the latency percentiles, and how much processing went on meanwhile.
//! Beside wrk a field tablet uploads a batch of three photos every second into an asset of its
//! own, and each upload's time to its answer is reported: what a client posting photos waits
//! while the service is busy. That asset is deleted when the load ends.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::Client;

#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    pub seconds: u64,
    pub connections: u32,
}

#[derive(Debug, Default, Serialize)]
pub struct Errors {
    pub connect: u64,
    pub read: u64,
    pub write: u64,
    pub timeout: u64,
    /// Answers that were not 2xx or 3xx.
    pub status: u64,
}

impl Errors {
    pub fn total(&self) -> u64 {
        self.connect + self.read + self.write + self.timeout + self.status
    }
}

#[derive(Debug, Serialize)]
pub struct LoadResult {
    pub seconds: f64,
    pub connections: u32,
    pub threads: u32,
    pub endpoints: Vec<String>,
    pub requests: u64,
    pub requests_per_s: f64,
    pub errors: Errors,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// Tasks of the asset not yet finished when the load started and when it ended.
    pub tasks_pending_before: i64,
    pub tasks_pending_after: i64,
    pub uploads: Uploads,
}

/// The tablet's uploads during the load: how many, how many refused or lost, and the time
/// from sending each to its answer.
#[derive(Debug, Default, Serialize)]
pub struct Uploads {
    pub batches: usize,
    pub photos_per_batch: usize,
    pub failed: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub max_ms: f64,
}

/// Photos of the tablet's batches, unlike each other (random 8 px blocks) so that none
/// duplicates another: 1024x768, made before the load starts.
fn tablet_photo(seed: u64) -> anyhow::Result<Vec<u8>> {
    use rand::{Rng, SeedableRng};
    let (w, h) = (1024u32, 768u32);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let bw = w.div_ceil(8);
    let blocks: Vec<[u8; 3]> = (0..bw * h.div_ceil(8)).map(|_| rng.gen()).collect();
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb(blocks[((y / 8) * bw + x / 8) as usize])
    });
    let mut out = std::io::Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85).encode_image(&img)?;
    Ok(out.into_inner())
}

const TABLET_BATCH: usize = 3;

/// One batch for each second of the load.
async fn tablet_batches(seconds: u64) -> anyhow::Result<Vec<Vec<(String, Vec<u8>)>>> {
    let batches = seconds.max(1) as usize;
    tokio::task::spawn_blocking(move || {
        (0..batches)
            .map(|b| {
                (0..TABLET_BATCH)
                    .map(|i| {
                        let seed = (b * TABLET_BATCH + i) as u64;
                        Ok((format!("tablet-{b}-{i}.jpg"), tablet_photo(seed)?))
                    })
                    .collect()
            })
            .collect()
    })
    .await?
}

/// Uploads one batch a second into a new asset until `stop`, timing each upload.
async fn tablet(
    client: &Client,
    photos: &[Vec<(String, Vec<u8>)>],
    stop: &tokio::sync::Notify,
) -> anyhow::Result<Uploads> {
    let asset = client
        .create("/v1/assets", serde_json::json!({"name": "tablet"}))
        .await?;
    let survey = client
        .create(
            &format!("/v1/assets/{asset}/surveys"),
            serde_json::json!({"name": "walk", "captured_on": "2026-01-01", "source": "manual"}),
        )
        .await?;
    let mut times = Vec::new();
    let mut failed = 0;
    let stopped = stop.notified();
    tokio::pin!(stopped);
    for files in photos {
        let started = Instant::now();
        let sent = client.upload(survey, files).await;
        match sent {
            Ok(r) if r.status().is_success() => {
                times.push(started.elapsed().as_secs_f64() * 1000.0)
            }
            _ => failed += 1,
        }
        let pause = Duration::from_secs(1).saturating_sub(started.elapsed());
        tokio::select! {
            _ = &mut stopped => break,
            _ = tokio::time::sleep(pause) => {}
        }
    }
    // The tablet's photos are noise that overlaps nothing: left in, their matching (reaching
    // further for photos that verified nothing) would hold the workers long after the load.
    client
        .send(
            reqwest::Method::DELETE,
            &format!("/v1/assets/{asset}"),
            None,
        )
        .await?;
    times.sort_by(f64::total_cmp);
    Ok(Uploads {
        batches: times.len() + failed,
        photos_per_batch: TABLET_BATCH,
        failed,
        p50_ms: super::percentile(&times, 0.5),
        p90_ms: super::percentile(&times, 0.9),
        max_ms: times.last().copied().unwrap_or(0.0),
    })
}

/// What `done()` of the wrk script prints, one JSON line.
#[derive(Debug, serde::Deserialize)]
struct WrkSummary {
    requests: u64,
    duration_us: f64,
    connect: u64,
    read: u64,
    write: u64,
    status: u64,
    timeout: u64,
    p50: f64,
    p90: f64,
    p99: f64,
    max: f64,
}

/// The wrk script: cycles through `paths` with the key, and prints the summary as JSON.
fn script(paths: &[String], key: &str) -> String {
    let list: Vec<String> = paths.iter().map(|p| format!("{p:?}")).collect();
    format!(
        r#"local paths = {{{}}}
local headers = {{["Authorization"] = "Bearer {key}"}}
local n = 0
request = function()
  n = n + 1
  return wrk.format("GET", paths[(n % #paths) + 1], headers)
end
done = function(summary, latency, requests)
  local e = summary.errors
  io.write(string.format(
    '{{"requests":%d,"duration_us":%d,"connect":%d,"read":%d,"write":%d,"status":%d,"timeout":%d,"p50":%d,"p90":%d,"p99":%d,"max":%d}}\n',
    summary.requests, summary.duration, e.connect, e.read, e.write, e.status, e.timeout,
    latency:percentile(50), latency:percentile(90), latency:percentile(99), latency.max))
end
"#,
        list.join(", ")
    )
}

/// Waits for the bench's asset to have photos and queued work, then runs wrk against it.
pub(super) async fn run(
    client: &Client,
    work: &Path,
    opts: LoadOptions,
) -> anyhow::Result<LoadResult> {
    let (asset, survey, image) = loop {
        let assets = client.get("/v1/assets?limit=1").await?;
        if let Some(asset) = assets["items"][0]["id"].as_i64() {
            let surveys = client
                .get(&format!("/v1/assets/{asset}/surveys?limit=1"))
                .await?;
            if let Some(survey) = surveys["items"][0]["id"].as_i64() {
                let images = client
                    .get(&format!("/v1/surveys/{survey}/images?limit=1"))
                    .await?;
                let total = images["total"].as_i64().unwrap_or(0);
                if let (true, Some(image)) = (total >= 10, images["items"][0]["id"].as_i64()) {
                    break (asset, survey, image);
                }
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let endpoints = vec![
        format!("/v1/assets/{asset}/chains?limit=50"),
        format!("/v1/surveys/{survey}/images?limit=50"),
        format!("/v1/tasks?asset={asset}&limit=50"),
        format!("/v1/assets/{asset}/progress"),
        format!("/v1/images/{image}/detections"),
    ];
    let script_path = work.join("load.lua");
    std::fs::write(&script_path, script(&endpoints, &client.key))?;
    let threads = trestle_core::machine::cores().clamp(1, 4) as u32;
    let batches = tablet_batches(opts.seconds).await?;
    let before = client.tasks_pending(asset).await?;
    let stop = tokio::sync::Notify::new();
    let uploads = tablet(client, &batches, &stop);
    let wrk = async {
        let output = wrk(threads, opts, &script_path, &client.base).await;
        stop.notify_one();
        output
    };
    let (output, uploads) = tokio::join!(wrk, uploads);
    let (output, uploads) = (output?, uploads?);
    let after = client.tasks_pending(asset).await?;
    let stdout = String::from_utf8_lossy(&output.stdout);
    anyhow::ensure!(
        output.status.success(),
        "wrk failed: {stdout}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let line = stdout
        .lines()
        .find(|l| l.starts_with("{\"requests\""))
        .ok_or_else(|| anyhow::anyhow!("wrk printed no summary: {stdout}"))?;
    let s: WrkSummary = serde_json::from_str(line)?;
    let seconds = s.duration_us / 1e6;
    Ok(LoadResult {
        seconds,
        connections: opts.connections,
        threads,
        endpoints,
        requests: s.requests,
        requests_per_s: s.requests as f64 / seconds.max(1e-9),
        errors: Errors {
            connect: s.connect,
            read: s.read,
            write: s.write,
            timeout: s.timeout,
            status: s.status,
        },
        p50_ms: s.p50 / 1000.0,
        p90_ms: s.p90 / 1000.0,
        p99_ms: s.p99 / 1000.0,
        max_ms: s.max / 1000.0,
        tasks_pending_before: before,
        tasks_pending_after: after,
        uploads,
    })
}

async fn wrk(
    threads: u32,
    opts: LoadOptions,
    script: &Path,
    base: &str,
) -> anyhow::Result<std::process::Output> {
    tokio::process::Command::new("wrk")
        .arg(format!("-t{threads}"))
        .arg(format!("-c{}", opts.connections.max(threads)))
        .arg(format!("-d{}s", opts.seconds))
        .arg("--timeout")
        .arg("10s")
        .arg("-s")
        .arg(script)
        .arg(base)
        .output()
        .await
        .map_err(|e| anyhow::anyhow!("running wrk (apt-get install -y wrk): {e}"))
}

impl LoadResult {
    pub fn markdown(&self) -> String {
        format!(
            "## Load: wrk on the read endpoints while the survey is processing\n\n\
             {} connections, {} wrk threads, {:.1} s; endpoints in turn: {}. The per-key rate limit is off, as in every bench variant.\n\n\
             | requests | requests/s | errors (connect / read / write / timeout / non-2xx) | p50 ms | p90 ms | p99 ms | max ms | tasks pending before → after |\n\
             |---|---|---|---|---|---|---|---|\n\
             | {} | {:.0} | {} / {} / {} / {} / {} | {:.1} | {:.1} | {:.1} | {:.1} | {} → {} |\n\n\
             Meanwhile a tablet uploaded a batch of {} photos (1024x768 JPEG) every second into an asset of its own; time from sending a batch to its answer:\n\n\
             | batches | failed | p50 ms | p90 ms | max ms |\n\
             |---|---|---|---|---|\n\
             | {} | {} | {:.0} | {:.0} | {:.0} |\n",
            self.connections,
            self.threads,
            self.seconds,
            self.endpoints
                .iter()
                .map(|e| format!("`{e}`"))
                .collect::<Vec<_>>()
                .join(", "),
            self.requests,
            self.requests_per_s,
            self.errors.connect,
            self.errors.read,
            self.errors.write,
            self.errors.timeout,
            self.errors.status,
            self.p50_ms,
            self.p90_ms,
            self.p99_ms,
            self.max_ms,
            self.tasks_pending_before,
            self.tasks_pending_after,
            self.uploads.photos_per_batch,
            self.uploads.batches,
            self.uploads.failed,
            self.uploads.p50_ms,
            self.uploads.p90_ms,
            self.uploads.max_ms,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_script_cycles_paths_and_prints_its_summary_as_json() {
        let s = script(&["/a".into(), "/b?x=1&y=2".into()], "k123");
        assert!(s.contains(r#"local paths = {"/a", "/b?x=1&y=2"}"#), "{s}");
        assert!(s.contains(r#"["Authorization"] = "Bearer k123""#));
        let line = r#"{"requests":10,"duration_us":2000000,"connect":0,"read":1,"write":0,"status":2,"timeout":0,"p50":1500,"p90":3000,"p99":9000,"max":12000}"#;
        let parsed: WrkSummary = serde_json::from_str(line).unwrap();
        assert_eq!((parsed.requests, parsed.read, parsed.status), (10, 1, 2));
        assert_eq!(parsed.p99, 9000.0);
    }
}

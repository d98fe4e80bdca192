//! The `load` variant of `trestle bench`: while the survey is processing, wrk (Debian's `wrk`)
//! drives the read endpoints integrators and the viewer poll (chains, images, tasks, progress,
//! detections) for a fixed time at a fixed number of connections. It reports requests, errors
//! of every kind and the latency percentiles, and how much processing went on meanwhile.

use std::path::Path;
use std::time::Duration;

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
    let threads = crate::config::cores().clamp(1, 4) as u32;
    let before = client.tasks_pending(asset).await?;
    let output = tokio::process::Command::new("wrk")
        .arg(format!("-t{threads}"))
        .arg(format!("-c{}", opts.connections.max(threads)))
        .arg(format!("-d{}s", opts.seconds))
        .arg("--timeout")
        .arg("10s")
        .arg("-s")
        .arg(&script_path)
        .arg(&client.base)
        .output()
        .await
        .map_err(|e| anyhow::anyhow!("running wrk (apt-get install -y wrk): {e}"))?;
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
    })
}

impl LoadResult {
    pub fn markdown(&self) -> String {
        format!(
            "## Load: wrk on the read endpoints while the survey is processing\n\n\
             {} connections, {} wrk threads, {:.1} s; endpoints in turn: {}. The per-key rate limit is off, as in every bench variant.\n\n\
             | requests | requests/s | errors (connect / read / write / timeout / non-2xx) | p50 ms | p90 ms | p99 ms | max ms | tasks pending before → after |\n\
             |---|---|---|---|---|---|---|---|\n\
             | {} | {:.0} | {} / {} / {} / {} / {} | {:.1} | {:.1} | {:.1} | {:.1} | {} → {} |\n",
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

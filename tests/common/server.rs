//! The real `trestle` binary on a free port, and a client for it.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use super::*;

/// Where a `Server` writes its stderr, in its data dir.
const SERVER_LOG: &str = "server.log";

/// The real `trestle` binary serving on a free port.
pub struct Server {
    pub child: Child,
    pub remote: Remote,
}

/// Where a server answers, and the admin key: what a client needs.
#[derive(Clone)]
pub struct Remote {
    pub base: String,
    pub key: String,
    pub data_dir: PathBuf,
    /// The server's `store.url` (`TRESTLE_STORE__URL`), None for the SQLite file in `data_dir`.
    pub store_url: Option<String>,
    /// The server's task lease (`TRESTLE_QUEUE__LEASE_SECS`, default 60 s).
    pub lease: Duration,
}

impl std::ops::Deref for Server {
    type Target = Remote;
    fn deref(&self) -> &Remote {
        &self.remote
    }
}

impl Server {
    pub fn start(data_dir: &Path, env: &[(&str, &str)]) -> Self {
        Self::launch("serve", data_dir, env)
    }

    /// A `trestle worker` process on `data_dir` (its health and metrics on a free port; it
    /// has no API, and `key` is empty).
    pub fn start_worker(data_dir: &Path, env: &[(&str, &str)]) -> Self {
        Self::launch("worker", data_dir, env)
    }

    fn launch(subcommand: &str, data_dir: &Path, env: &[(&str, &str)]) -> Self {
        let dir = data_dir.to_str().expect("a UTF-8 data dir");
        Self::launch_with(
            &[subcommand, "--listen", "127.0.0.1:0", "--data-dir", dir],
            data_dir,
            env,
        )
    }

    /// The binary with these arguments (a subcommand first), its data in `data_dir` (which
    /// the arguments or `env` must name), answering on the address it prints.
    pub fn launch_with(args: &[&str], data_dir: &Path, env: &[(&str, &str)]) -> Self {
        let mut command = Command::new(env!("CARGO_BIN_EXE_trestle"));
        command
            .args(args)
            .current_dir(repo())
            .env("TRESTLE_RATE_LIMIT__PER_SECOND", "0")
            .env("RUST_LOG", "warn")
            .envs(store_url_for(data_dir).map(|url| ("TRESTLE_STORE__URL", url)))
            .envs(blobs_url_for(data_dir).map(|url| ("TRESTLE_BLOBS__URL", url)))
            .envs(
                blobs_url_for(data_dir)
                    .map(|_| S3_ENV)
                    .into_iter()
                    .flatten(),
            )
            .stdout(Stdio::piped())
            // Warnings and errors go to <data-dir>/server.log (see `log_tail`); with
            // TEST_SERVER_LOGS=1 beside the test's own output instead.
            .stderr(if std::env::var_os("TEST_SERVER_LOGS").is_some() {
                Stdio::inherit()
            } else {
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(data_dir.join(SERVER_LOG))
                    .map_or_else(|_| Stdio::null(), Stdio::from)
            });
        let mut lease_secs = trestle::config::Config::default().queue.lease_secs;
        let mut store_url = store_url_for(data_dir);
        for (k, v) in env {
            command.env(k, v);
            if *k == "TRESTLE_STORE__URL" {
                store_url = Some(v.to_string());
            }
            if *k == "TRESTLE_QUEUE__LEASE_SECS" {
                lease_secs = v.parse().unwrap();
            }
        }
        let mut child = command.spawn().expect("start trestle");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let base = loop {
            let line = lines
                .next()
                .expect("trestle exited before listening")
                .unwrap();
            if let Some(addr) = line.strip_prefix("listening on ") {
                break addr.trim().to_string();
            }
        };
        std::thread::spawn(move || for _ in lines {});
        let key = match args[0] {
            "worker" => String::new(),
            _ => std::fs::read_to_string(data_dir.join("admin.key"))
                .unwrap()
                .trim()
                .to_string(),
        };
        Self {
            child,
            remote: Remote {
                base,
                key,
                data_dir: data_dir.to_path_buf(),
                store_url,
                lease: Duration::from_secs(lease_secs),
            },
        }
    }

    pub fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Remote {
    /// The end of what the servers of this data dir logged: for a failure's message.
    pub fn log_tail(&self) -> String {
        let log = std::fs::read_to_string(self.data_dir.join(SERVER_LOG)).unwrap_or_default();
        let start = log.len().saturating_sub(4000);
        let start = (start..log.len())
            .find(|&i| log.is_char_boundary(i))
            .unwrap_or(log.len());
        format!("server log (end):\n{}", &log[start..])
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let r = client()
            .get(self.url(path))
            .bearer_auth(&self.key)
            .send()
            .await
            .unwrap();
        r.json().await.unwrap()
    }

    pub async fn post_json(&self, path: &str, body: Value) -> Value {
        let r = client()
            .post(self.url(path))
            .bearer_auth(&self.key)
            .json(&body)
            .send()
            .await
            .unwrap();
        r.json().await.unwrap()
    }

    /// Posts photos to a survey; Err when the server is gone.
    pub async fn upload(
        &self,
        survey: i64,
        files: &[(&str, &[u8])],
    ) -> reqwest::Result<reqwest::Response> {
        let (boundary, body) = multipart(files);
        client()
            .post(self.url(&format!("/v1/surveys/{survey}/images")))
            .bearer_auth(&self.key)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
    }

    /// A new asset with one survey; returns the survey id.
    pub async fn new_survey(&self) -> i64 {
        let asset = self
            .post_json("/v1/assets", json!({"name": "bridge"}))
            .await;
        let survey = self
            .post_json(
                &format!("/v1/assets/{}/surveys", asset["id"]),
                json!({"name": "s", "captured_on": "2026-01-01", "source": "uav"}),
            )
            .await;
        survey["id"].as_i64().unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap()
}

impl Server {
    /// Waits up to `limit` for the process to end by itself; its exit code, None if it still runs.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<i32> {
        let started = Instant::now();
        while started.elapsed() < limit {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status.code().unwrap_or(-1));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

//! Bench variants that run the service as it runs across machines: the rows in PostgreSQL
//! (`--store-url`), the photos in an S3-compatible bucket (`--blobs-url`), the bench's own
//! service as the API only (`queue.workers = 0`) and `trestle worker` processes beside it, each
//! with a data directory of its own.
//!
//! - `postgres`: one worker process, with the configured number of task workers;
//! - `postgres-2`: two worker processes of one task worker each, each held to one CPU
//!   (`taskset`);
//! - `postgres-kill`: as `postgres-2`, with the first worker killed (SIGKILL) 10 times while
//!   the survey runs and started again each time; the other finishes whatever it left.
//!
//! Each run empties the database (`DROP SCHEMA public CASCADE`) and uses a prefix of its own in
//! the bucket, so point `--store-url` at a database for the bench alone.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use trestle::config::Config;

/// How a variant's tasks are run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Spec {
    pub workers: usize,
    /// Each worker process held to one CPU, with one task worker.
    pub one_cpu_each: bool,
    /// How many times the first worker is killed during the survey.
    pub kills: usize,
}

impl Spec {
    /// The spec a variant's name asks for; None for a variant run in the bench's own process.
    pub fn of(label: &str) -> Option<Spec> {
        match label {
            "postgres" => Some(Spec {
                workers: 1,
                one_cpu_each: false,
                kills: 0,
            }),
            "postgres-2" => Some(Spec {
                workers: 2,
                one_cpu_each: true,
                kills: 0,
            }),
            "postgres-kill" => Some(Spec {
                workers: 2,
                one_cpu_each: true,
                kills: 10,
            }),
            _ => None,
        }
    }
}

/// Where the distributed variants keep their rows and photos.
#[derive(Debug, Clone, Default)]
pub struct Shared {
    pub store_url: Option<String>,
    pub blobs_url: Option<String>,
    /// The bench's `--config`, handed to the worker processes.
    pub config_file: Option<PathBuf>,
}

impl Shared {
    pub fn new(store_url: Option<String>, blobs_url: Option<String>) -> Shared {
        Shared {
            store_url,
            blobs_url,
            config_file: None,
        }
    }

    /// `config` for run `run` of variant `label`: for a distributed variant the API only, on
    /// the shared database and bucket. Whatever the variant, a run starts from nothing: an
    /// emptied database where the rows are in PostgreSQL, a fresh prefix where the photos are
    /// in a bucket (as its data directory is emptied).
    pub async fn prepare(
        &self,
        mut config: Config,
        label: &str,
        run: usize,
    ) -> anyhow::Result<Config> {
        if Spec::of(label).is_some() {
            let (Some(store), Some(blobs)) = (&self.store_url, &self.blobs_url) else {
                anyhow::bail!(
                    "variant {label} needs --store-url (PostgreSQL) and --blobs-url (a bucket)"
                );
            };
            config.store.url = Some(store.clone());
            config.blobs.url = Some(blobs.clone());
            config.queue.workers = 0;
        }
        if let Some(store) = &config.store.url {
            empty_database(store).await?;
        }
        if let Some(blobs) = &config.blobs.url {
            let fresh = format!("{label}-{run}-{}", uuid::Uuid::new_v4().simple());
            config.blobs.url = Some(with_prefix(blobs, &fresh));
        }
        Ok(config)
    }
}

async fn empty_database(url: &str) -> anyhow::Result<()> {
    use sqlx::Connection;
    let mut conn = sqlx::PgConnection::connect(url).await?;
    sqlx::raw_sql("DROP SCHEMA public CASCADE; CREATE SCHEMA public;")
        .execute(&mut conn)
        .await?;
    conn.close().await?;
    Ok(())
}

/// `s3://bucket/prefix?query` with `/more` added to its prefix.
fn with_prefix(url: &str, more: &str) -> String {
    let (path, query) = url
        .split_once('?')
        .map_or((url, None), |(p, q)| (p, Some(q)));
    let path = format!("{}/{more}", path.trim_end_matches('/'));
    match query {
        Some(q) => format!("{path}?{q}"),
        None => path,
    }
}

/// The worker processes of one run.
pub struct Workers {
    spec: Spec,
    config: Config,
    shared: Shared,
    root: PathBuf,
    children: Vec<Child>,
    pub kills: usize,
}

impl Workers {
    pub fn start(
        spec: Spec,
        config: &Config,
        shared: &Shared,
        root: &Path,
    ) -> anyhow::Result<Workers> {
        let mut workers = Workers {
            spec,
            config: config.clone(),
            shared: shared.clone(),
            root: root.to_path_buf(),
            children: Vec::new(),
            kills: 0,
        };
        for i in 0..spec.workers {
            let child = workers.spawn(i)?;
            workers.children.push(child);
        }
        Ok(workers)
    }

    fn spawn(&self, i: usize) -> anyhow::Result<Child> {
        let trestle = std::env::current_exe()?.with_file_name("trestle");
        anyhow::ensure!(trestle.exists(), "{} is not built", trestle.display());
        let mut command = if self.spec.one_cpu_each {
            let cpu = i % trestle_core::machine::cores().max(1);
            let mut c = Command::new("taskset");
            c.args(["-c", &cpu.to_string()]).arg(&trestle);
            c
        } else {
            Command::new(&trestle)
        };
        let dir = self.root.join(format!("worker-{i}"));
        std::fs::create_dir_all(&dir)?;
        if let Some(file) = &self.shared.config_file {
            command.arg("--config").arg(file);
        }
        command
            .args(["worker", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(&dir)
            .env(
                "TRESTLE_STORE__URL",
                self.config.store.url.as_deref().unwrap_or_default(),
            )
            .env(
                "TRESTLE_BLOBS__URL",
                self.config.blobs.url.as_deref().unwrap_or_default(),
            )
            .env("TRESTLE_MODELS__DIR", &self.config.models.dir)
            .env(
                "TRESTLE_MODELS__ONNXRUNTIME",
                &self.config.models.onnxruntime,
            )
            .env("TRESTLE_LOG_LEVEL", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        if self.spec.one_cpu_each {
            command
                .env("TRESTLE_QUEUE__WORKERS", "1")
                .env("TRESTLE_QUEUE__CPU_THREADS", "1");
        }
        Ok(command.spawn()?)
    }

    /// Kills the first worker (SIGKILL) and starts it again, as a machine lost and replaced.
    pub fn kill_first(&mut self) -> anyhow::Result<()> {
        let first = &mut self.children[0];
        first.kill()?;
        first.wait()?;
        self.kills += 1;
        self.children[0] = self.spawn(0)?;
        Ok(())
    }

    /// Kills the first worker `spec.kills` times, `every` apart, while `until` is unfinished.
    pub async fn keep_killing(
        &mut self,
        every: Duration,
        done: &tokio::sync::watch::Receiver<bool>,
    ) -> anyhow::Result<()> {
        while self.kills < self.spec.kills && !*done.borrow() {
            tokio::time::sleep(every).await;
            if *done.borrow() {
                break;
            }
            self.kill_first()?;
        }
        Ok(())
    }

    /// Stops every worker (SIGTERM, then SIGKILL after 30 s).
    pub fn stop(mut self) {
        for child in &mut self.children {
            // SAFETY: a signal to a child this value started.
            unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
        }
        for child in &mut self.children {
            let deadline = std::time::Instant::now() + Duration::from_secs(30);
            while child.try_wait().ok().flatten().is_none() {
                if std::time::Instant::now() > deadline {
                    let _ = child.kill();
                    let _ = child.wait();
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_gets_a_prefix_of_its_own() {
        assert_eq!(
            with_prefix("s3://b/photos?endpoint=http://h:9000&region=r", "run-1"),
            "s3://b/photos/run-1?endpoint=http://h:9000&region=r"
        );
        assert_eq!(with_prefix("s3://b", "x"), "s3://b/x");
    }

    #[test]
    fn variant_names_choose_the_processes() {
        assert_eq!(Spec::of("postgres").unwrap().workers, 1);
        assert!(Spec::of("postgres-2").unwrap().one_cpu_each);
        assert_eq!(Spec::of("postgres-kill").unwrap().kills, 10);
        assert!(Spec::of("retrieval").is_none());
    }
}

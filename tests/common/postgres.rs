//! A throwaway PostgreSQL cluster for the tests that run the store on PostgreSQL (Debian's
//! `postgresql-15`, installed by `scripts/bootstrap --test`): `initdb` in a temporary folder,
//! the server on a free port of 127.0.0.1, one database per test. `initdb` and `pg_ctl`
//! refuse root, so as root they run as the `postgres` user.
//!
//! `TEST_STORE=postgres` runs every test's in-process app (`test_config`) and every
//! server process the tests start on a database of one such cluster per test binary;
//! `postgres+s3` also puts their photos in a bucket of one moto server per test binary.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

pub struct Postgres {
    dir: PathBuf,
    bin: PathBuf,
    pub port: u16,
    databases: AtomicUsize,
    stopped: std::sync::atomic::AtomicBool,
}

/// The folder of the newest PostgreSQL's programs, if one is installed.
fn bin_dir() -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .flatten()
        .map(|e| e.path().join("bin"))
        .filter(|bin| bin.join("initdb").exists())
        .collect();
    found.sort();
    found.pop()
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// `program` of PostgreSQL's, as the `postgres` user where this runs as root.
fn as_owner(program: &Path) -> Command {
    if is_root() {
        let mut command = Command::new("runuser");
        command.args(["-u", "postgres", "--"]).arg(program);
        command
    } else {
        Command::new(program)
    }
}

fn run(mut command: Command, what: &str) {
    let out = command.output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what} failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Whether the tests' stores are on PostgreSQL (`TEST_STORE=postgres`, or
/// `postgres+s3` with the photos in a bucket too).
pub fn postgres_wanted() -> bool {
    std::env::var("TEST_STORE").is_ok_and(|v| v == "postgres" || v == "postgres+s3")
}

/// Whether the tests' photos are in a bucket (`TEST_STORE=postgres+s3`).
pub fn bucket_wanted() -> bool {
    std::env::var("TEST_STORE").is_ok_and(|v| v == "postgres+s3")
}

impl Postgres {
    /// A cluster of its own, stopped when dropped; None, with the reason printed, where
    /// PostgreSQL is not installed.
    pub fn start() -> Option<Postgres> {
        let Some(bin) = bin_dir() else {
            eprintln!("skipping: PostgreSQL is not installed (scripts/bootstrap --test installs postgresql-15)");
            return None;
        };
        let dir = std::env::temp_dir().join(format!(
            "trestle-pg-{}-{}",
            std::process::id(),
            rand_suffix()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        if is_root() {
            run(
                {
                    let mut c = Command::new("chown");
                    c.args(["postgres:postgres"]).arg(&dir);
                    c
                },
                "chown",
            );
        }
        let data = dir.join("data");
        let mut initdb = as_owner(&bin.join("initdb"));
        initdb
            .args([
                "-A", "trust", "-U", "postgres", "-E", "UTF8", "--locale", "C", "-D",
            ])
            .arg(&data);
        run(initdb, "initdb");
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let options = format!(
            "-p {port} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off \
             -c full_page_writes=off -c max_connections=300 -c shared_buffers=64MB",
            dir.display()
        );
        let mut pg_ctl = as_owner(&bin.join("pg_ctl"));
        pg_ctl
            .args(["-w", "-t", "60", "-D"])
            .arg(&data)
            .args(["-o", &options, "-l"])
            .arg(dir.join("log"))
            .arg("start");
        run(pg_ctl, "pg_ctl start");
        let server = Postgres {
            dir,
            bin,
            port,
            databases: AtomicUsize::new(0),
            stopped: Default::default(),
        };
        let start = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                start.elapsed() < Duration::from_secs(60),
                "PostgreSQL did not start"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        Some(server)
    }

    /// One cluster for the whole test binary, stopped when the binary exits.
    pub fn shared() -> Option<&'static Postgres> {
        static SHARED: OnceLock<Option<Postgres>> = OnceLock::new();
        SHARED
            .get_or_init(|| {
                let started = Postgres::start();
                if started.is_some() {
                    extern "C" fn stop_shared() {
                        if let Some(Some(pg)) = SHARED.get() {
                            pg.stop();
                        }
                    }
                    // SAFETY: registers a plain function to run at exit.
                    unsafe { libc::atexit(stop_shared) };
                }
                started
            })
            .as_ref()
    }

    /// A new, empty database; its `store.url`.
    pub fn database(&self) -> String {
        let name = format!(
            "trestle_{}",
            self.databases.fetch_add(1, Ordering::SeqCst) + 1
        );
        let mut createdb = self.client("createdb");
        createdb.arg(&name);
        run(createdb, "createdb");
        self.url(&name)
    }

    /// One of PostgreSQL's client programs, connected to this cluster as its superuser.
    fn client(&self, program: &str) -> Command {
        let mut command = as_owner(&self.bin.join(program));
        command.args([
            "-h",
            "127.0.0.1",
            "-p",
            &self.port.to_string(),
            "-U",
            "postgres",
        ]);
        command
    }

    /// A login role with a password and an empty database it owns (not a superuser), as
    /// an operator makes for the service; the role's `store.url`.
    pub fn owned_database(&self, user: &str, password: &str, database: &str) -> String {
        let mut psql = self.client("psql");
        psql.args([
            "-v",
            "ON_ERROR_STOP=1",
            "-c",
            &format!("CREATE ROLE \"{user}\" LOGIN PASSWORD '{password}'"),
            "-c",
            &format!("CREATE DATABASE \"{database}\" OWNER \"{user}\""),
        ]);
        run(psql, "psql");
        self.url_as(&format!("{user}:{password}"), database)
    }

    pub fn url(&self, database: &str) -> String {
        self.url_as("postgres", database)
    }

    /// The `store.url` of `database` for `login` (`user` or `user:password`).
    fn url_as(&self, login: &str, database: &str) -> String {
        format!("postgres://{login}@127.0.0.1:{}/{database}", self.port)
    }

    fn stop(&self) {
        if self.stopped.swap(true, Ordering::SeqCst) {
            return;
        }
        let mut pg_ctl = as_owner(&self.bin.join("pg_ctl"));
        pg_ctl
            .args(["-D"])
            .arg(self.dir.join("data"))
            .args(["-m", "immediate", "stop"]);
        let _ = pg_ctl.output();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        self.stop();
    }
}

fn rand_suffix() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_nanos(),
    );
    h.finish()
}

/// With `TEST_STORE=postgres`, the database of the store in `data_dir` (made on first
/// asking, one per data directory, so processes started on one directory share it); otherwise
/// None (the store is the SQLite file in the data directory).
pub fn store_url_for(data_dir: &Path) -> Option<String> {
    static BY_DIR: OnceLock<std::sync::Mutex<std::collections::HashMap<PathBuf, String>>> =
        OnceLock::new();
    if !postgres_wanted() {
        return None;
    }
    let pg = Postgres::shared().expect("TEST_STORE=postgres needs PostgreSQL installed");
    let mut by_dir = BY_DIR.get_or_init(Default::default).lock().unwrap();
    Some(
        by_dir
            .entry(data_dir.to_path_buf())
            .or_insert_with(|| pg.database())
            .clone(),
    )
}

/// With `TEST_STORE=postgres+s3`, the `blobs.url` of the store in `data_dir` (a prefix
/// of its own in one bucket, shared by processes started on one directory); otherwise None.
pub fn blobs_url_for(data_dir: &Path) -> Option<String> {
    static BY_DIR: OnceLock<std::sync::Mutex<std::collections::HashMap<PathBuf, String>>> =
        OnceLock::new();
    static SHARED: OnceLock<Option<super::S3Server>> = OnceLock::new();
    if !bucket_wanted() {
        return None;
    }
    let s3 = SHARED
        .get_or_init(|| {
            let server = super::S3Server::start()?;
            server.create_bucket_blocking("trestle");
            // The in-process apps' bucket clients read their keys from the environment,
            // set here once, before the first of them is made.
            for (k, v) in super::S3_ENV {
                std::env::set_var(k, v);
            }
            extern "C" fn stop_shared() {
                if let Some(Some(s3)) = SHARED.get() {
                    s3.kill();
                }
            }
            // SAFETY: registers a plain function to run at exit.
            unsafe { libc::atexit(stop_shared) };
            Some(server)
        })
        .as_ref()
        .expect("TEST_STORE=postgres+s3 needs moto (scripts/bootstrap --test)");
    let mut by_dir = BY_DIR.get_or_init(Default::default).lock().unwrap();
    let n = by_dir.len() + 1;
    Some(
        by_dir
            .entry(data_dir.to_path_buf())
            .or_insert_with(|| {
                format!(
                    "s3://trestle/test-{n}?endpoint={}&region=us-east-1",
                    s3.endpoint
                )
            })
            .clone(),
    )
}

/// The store of `data_dir`, as a process started on it opens it (SQLite's file there, or its
/// PostgreSQL database under `TEST_STORE`).
pub async fn open_store(data_dir: &Path) -> trestle::store::Db {
    trestle::store::Db::connect(
        store_url_for(data_dir).as_deref(),
        &data_dir.join("trestle.db"),
    )
    .await
    .unwrap()
}

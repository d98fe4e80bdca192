//! The store on PostgreSQL (`store.url`), the way many machines share it: an API process and
//! worker processes, each with a data directory of its own (nothing shared on disk), on one
//! PostgreSQL database and one S3-compatible bucket, run as `docker/compose.yaml` runs them.
//! A survey chains there as it does in one process on SQLite, through a worker killed with
//! SIGKILL mid-task; claims from many
//! connections at once take each task once, keep one chains task per asset running, and
//! leave an event log that a reader following it by cursor reads whole.
//!
//! Each test makes its own throwaway cluster (`common::Postgres`); where PostgreSQL is not
//! installed they say so and pass (`scripts/bootstrap --test` installs it, as CI does).
//! `TEST_STORE=postgres` runs the rest of the suite on PostgreSQL too.

use std::collections::{BTreeMap, HashSet};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use trestle::store::{events, tasks, Db};

use crate::common::*;

#[tokio::test]
async fn the_compose_set_up_run_here_chains_a_survey_as_one_sqlite_process_does() {
    let (Some(pg), Some(s3)) = (Postgres::start(), S3Server::start()) else {
        return;
    };
    let compose = Compose::read();
    let sim = simulated_flight(8, 5).await;

    // One process, SQLite and its own folder: the chains to expect.
    let alone = tempfile::tempdir().unwrap();
    let one = Server::start(alone.path(), &[]);
    let asset = import_survey(&one, sim.path()).await;
    wait_all_finished(&one).await;
    let expected = chain_sets(&one, asset).await;
    assert!(!expected.is_empty());
    drop(one);

    // docker/compose.yaml's postgres and bucket services, made here as their images make
    // them: the postgres service's user and database, and the bucket, versioned.
    let api_env: BTreeMap<String, String> = compose.process("api").env.into_iter().collect();
    let database = compose.environment("postgres");
    let owned = pg.owned_database(
        &database["POSTGRES_USER"],
        &database["POSTGRES_PASSWORD"],
        &database["POSTGRES_DB"],
    );
    let on_this_host = |value: &str, folder: &Path| -> String {
        if value.starts_with("0.0.0.0:") {
            // Each container has its own network; here each process takes a free port.
            return "127.0.0.1:0".into();
        }
        if value == "/data" {
            // Each container's volume: a folder of its own.
            return folder.to_str().unwrap().into();
        }
        value
            .replace("@postgres:5432/", &format!("@127.0.0.1:{}/", pg.port))
            .replace("http://minio:9000", &s3.endpoint)
            // The image's models and ONNX Runtime: this checkout's.
            .replace("/app/", &format!("{}/", repo().display()))
    };
    assert_eq!(
        on_this_host(&api_env["TRESTLE_STORE__URL"], Path::new("/")),
        owned,
        "the services' store.url is the postgres service's user, password and database"
    );
    let blobs = &api_env["TRESTLE_BLOBS__URL"];
    let bucket = blobs
        .strip_prefix("s3://")
        .unwrap()
        .split('/')
        .next()
        .unwrap();
    s3.bucket(bucket, "").await;
    s3.enable_versioning(bucket).await;
    let minio = compose.environment("minio");
    assert_eq!(api_env["AWS_ACCESS_KEY_ID"], minio["MINIO_ROOT_USER"]);
    assert_eq!(
        api_env["AWS_SECRET_ACCESS_KEY"],
        minio["MINIO_ROOT_PASSWORD"]
    );

    // A container of `service` as a process of the binary on `folder`. The test's one
    // change: a short lease, so that a killed worker's task comes back within seconds.
    let start = |service: &str, folder: &Path| -> Server {
        let process = compose.process(service);
        let args: Vec<String> = process
            .args
            .iter()
            .map(|a| on_this_host(a, folder))
            .collect();
        let mut env: Vec<(String, String)> = process
            .env
            .iter()
            .map(|(k, v)| (k.clone(), on_this_host(v, folder)))
            .collect();
        env.push(("TRESTLE_QUEUE__LEASE_SECS".into(), "4".into()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        Server::launch_with(&args, folder, &env)
    };

    // The API and the two worker replicas, each with a folder of its own.
    assert_eq!(compose.replicas("worker"), 2);
    let folders: Vec<tempfile::TempDir> = (0..3).map(|_| tempfile::tempdir().unwrap()).collect();
    let api = start("api", folders[0].path());
    let mut first = start("worker", folders[1].path());
    let asset = import_survey(&api, sim.path()).await;
    // The first worker is killed while it holds a task; the second, and the first started
    // again on its folder, finish the survey.
    let waiting = Instant::now();
    loop {
        let list = api.get_json("/v1/tasks?status=processing").await;
        if !list["items"].as_array().unwrap().is_empty() {
            break;
        }
        assert!(
            waiting.elapsed() < Duration::from_secs(120),
            "no task was claimed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    first.kill9();
    let workers = [
        start("worker", folders[2].path()),
        start("worker", folders[1].path()),
    ];
    let tasks = wait_all_finished(&api).await;
    assert_eq!(
        chain_sets(&api, asset).await,
        expected,
        "{}",
        api.log_tail()
    );
    let failed: Vec<_> = tasks["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["status"] != "succeeded")
        .collect();
    assert!(failed.is_empty(), "every task succeeded: {failed:?}");
    assert_eq!(tasks_run(&api.base).await, 0.0, "the API ran no task");
    // Nothing of the survey lies in the API's folder beyond its key and log.
    let photos_on_disk: Vec<_> = files_under(folders[0].path())
        .into_iter()
        .filter(|f| f.extension().is_some_and(|e| e == "jpg" || e == "png"))
        .collect();
    assert!(photos_on_disk.is_empty(), "{photos_on_disk:?}");
    assert!(!folders[0].path().join("trestle.db").exists());

    // The workers' health check, as compose.yaml gives it, on the port the worker listens on.
    let worker_args = compose.process("worker").args;
    let listen = &worker_args[worker_args.iter().position(|a| a == "--listen").unwrap() + 1];
    let port = listen.rsplit_once(':').unwrap().1;
    let mut check = compose.healthcheck("worker");
    assert_eq!(check.remove(0), "trestle");
    let addr = check.iter().position(|a| a == "--addr").unwrap() + 1;
    assert_eq!(check[addr], format!("127.0.0.1:{port}"));
    for worker in &workers {
        check[addr] = worker.base.trim_start_matches("http://").to_string();
        let status = std::process::Command::new(env!("CARGO_BIN_EXE_trestle"))
            .args(&check)
            .status()
            .unwrap();
        assert!(status.success(), "{check:?}");
    }
}

/// What the claimers saw: each task's claims, and whether two chains tasks of one asset ever
/// ran at once.
#[derive(Default)]
struct Seen {
    claims: BTreeMap<i64, usize>,
    running_chains: HashSet<i64>,
    overlapping: Vec<i64>,
}

#[tokio::test]
async fn claims_from_many_connections_take_each_task_once_and_leave_an_event_log_read_whole() {
    let Some(pg) = Postgres::start() else {
        return;
    };
    let url = pg.database();
    let dir = tempfile::tempdir().unwrap();
    let db = Db::connect(Some(&url), &dir.path().join("unused.db"))
        .await
        .unwrap();
    let mut tx = db.write().await.unwrap();
    let mut total = 0;
    for asset in 1..=3 {
        for i in 0..40 {
            let kind = if i % 4 == 0 { "chains" } else { "match" };
            tasks::enqueue(
                &mut tx,
                &tasks::NewTask {
                    kind,
                    asset_id: Some(asset),
                    max_attempts: 1,
                    ..Default::default()
                },
            )
            .await
            .unwrap();
            total += 1;
        }
    }
    tx.commit().await.unwrap();

    // A reader follows the event log by cursor while the claims run, as a stream or a
    // webhook does: it must miss none of the events the claims write.
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let reader = {
        let db = Db::connect(Some(&url), &dir.path().join("unused.db"))
            .await
            .unwrap();
        let done = done.clone();
        tokio::spawn(async move {
            let mut cursor = 0;
            let mut read = Vec::new();
            loop {
                let finished = done.load(std::sync::atomic::Ordering::SeqCst);
                let page = events::after(&db, cursor, None, None, 1000).await.unwrap();
                if let Some(last) = page.last() {
                    cursor = last.id;
                }
                read.extend(page.iter().map(|e| e.id));
                if finished {
                    return read;
                }
            }
        })
    };

    let seen = Arc::new(Mutex::new(Seen::default()));
    let mut claimers = Vec::new();
    for n in 0..6 {
        // Each claimer its own pool, as another machine would have.
        let db = Db::connect(Some(&url), &dir.path().join("unused.db"))
            .await
            .unwrap();
        let seen = seen.clone();
        claimers.push(tokio::spawn(async move {
            let owner = format!("claimer-{n}");
            while let Some(task) = tasks::claim(&db, &owner, 60_000, &["chains", "match"])
                .await
                .unwrap()
            {
                let asset = task.asset_id.unwrap();
                {
                    let mut seen = seen.lock().unwrap();
                    *seen.claims.entry(task.id).or_default() += 1;
                    if task.kind == "chains" && !seen.running_chains.insert(asset) {
                        seen.overlapping.push(task.id);
                    }
                }
                tokio::time::sleep(Duration::from_millis(3)).await;
                let mut tx = db.write().await.unwrap();
                if task.kind == "chains" {
                    seen.lock().unwrap().running_chains.remove(&asset);
                }
                assert!(tasks::succeed(&mut tx, task.id, &owner).await.unwrap());
                // A write that goes on after its event (a handler's results): another
                // write's later event must not commit before it.
                tokio::time::sleep(Duration::from_millis(2)).await;
                tx.commit().await.unwrap();
            }
        }));
    }
    for claimer in claimers {
        claimer.await.unwrap();
    }
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    let read = reader.await.unwrap();
    let all = events::after(&db, 0, None, None, 100_000).await.unwrap();
    assert_eq!(
        all.len(),
        3 * total + 3,
        "an event per enqueue, claim and success"
    );
    let all: Vec<i64> = all.iter().map(|e| e.id).collect();
    let missed: Vec<&i64> = all.iter().filter(|id| !read.contains(id)).collect();
    assert!(
        missed.is_empty(),
        "the reader by cursor missed events {missed:?}"
    );
    assert_eq!(read, all);
    assert_eq!(tasks::unfinished(&db, None).await.unwrap(), 0);
    let seen = seen.lock().unwrap();
    assert_eq!(seen.claims.len(), total, "every task was claimed");
    assert!(
        seen.claims.values().all(|&n| n == 1),
        "no task was claimed twice"
    );
    assert!(
        seen.overlapping.is_empty(),
        "two chains tasks of one asset ran at once: {:?}",
        seen.overlapping
    );
}

#[tokio::test]
async fn a_store_url_of_another_engine_stops_the_start_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = test_config(dir.path());
    config.store.url = Some("mysql://trestle@db/trestle".into());
    let err = trestle::Service::start(config).await.err().unwrap();
    assert!(
        err.to_string()
            .contains("store.url must start with postgres://"),
        "{err}"
    );
}

//! The API and the workers as separate processes on one store: `trestle serve --workers 0`
//! answers the API and runs nothing; `trestle worker` processes run the queue and answer only
//! their health and metrics. A survey chains the same through them as through one process,
//! and a process that starts never takes over a live process's task.

use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::*;

#[tokio::test]
async fn an_api_and_two_worker_processes_chain_a_survey_as_one_process_does() {
    let sim = simulated_flight(8, 5).await;

    let alone = tempfile::tempdir().unwrap();
    let one = Server::start(alone.path(), &[]);
    let asset = import_survey(&one, sim.path()).await;
    wait_all_finished(&one).await;
    let expected = chain_sets(&one, asset).await;
    assert!(!expected.is_empty());
    drop(one);

    let shared = tempfile::tempdir().unwrap();
    let api = Server::start(shared.path(), &[("TRESTLE_QUEUE__WORKERS", "0")]);
    let workers: Vec<Server> = (0..2)
        .map(|_| Server::start_worker(shared.path(), &[("TRESTLE_QUEUE__WORKERS", "1")]))
        .collect();
    // A worker answers its health and metrics, and no API.
    for w in &workers {
        let health = client().get(w.url("/healthz")).send().await.unwrap();
        assert_eq!(health.status().as_u16(), 200);
        let api_route = client().get(w.url("/v1/assets")).send().await.unwrap();
        assert_eq!(api_route.status().as_u16(), 404);
    }
    let asset = import_survey(&api, sim.path()).await;
    wait_all_finished(&api).await;
    assert_eq!(
        chain_sets(&api, asset).await,
        expected,
        "{}",
        api.log_tail()
    );
    assert_eq!(
        tasks_run(&api.base).await,
        0.0,
        "the API process ran no task"
    );
    for w in &workers {
        assert!(tasks_run(&w.base).await > 0.0, "each worker ran tasks");
    }
}

/// The queue's row of task `id`.
async fn task(server: &Server, id: i64) -> Value {
    server.get_json(&format!("/v1/tasks/{id}")).await
}

#[tokio::test]
async fn a_process_that_starts_leaves_a_live_workers_task_alone() {
    let dir = tempfile::tempdir().unwrap();
    let api = Server::start(dir.path(), &[("TRESTLE_QUEUE__WORKERS", "0")]);
    // Worker one holds its first task for 8 s.
    let _slow = Server::start_worker(
        dir.path(),
        &[
            ("TRESTLE_QUEUE__WORKERS", "1"),
            ("FAILPOINTS", "task.run=1*sleep8000"),
        ],
    );
    let survey = api.new_survey().await;
    let up = api
        .upload(survey, &[("IMG_0001.jpg", &jpeg(320, 240, 1))])
        .await
        .unwrap();
    assert_eq!(up.status().as_u16(), 201);
    let start = Instant::now();
    let held = loop {
        let list = api.get_json("/v1/tasks?status=processing").await;
        if let Some(t) = list["items"].as_array().unwrap().first() {
            break t["task_id"].as_i64().unwrap();
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no task was claimed"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    // A second worker starts while the first runs it: the task is not taken from it.
    let _other = Server::start_worker(dir.path(), &[("TRESTLE_QUEUE__WORKERS", "1")]);
    assert_eq!(task(&api, held).await["status"], "processing");
    wait_all_finished(&api).await;
    let done = task(&api, held).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    assert_eq!(
        done["attempts"], 1,
        "run once, by the worker that held it: {done}"
    );
}

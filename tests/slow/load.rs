//! The load harness of `trestle-lab bench --variants load` end to end on a small simulated
//! survey: wrk drives the read endpoints and a tablet posts photos while the survey processes,
//! and every request is answered without error. (`scripts/bootstrap --test` installs wrk.) The figures themselves
//! come from the bench (docs/reliability.md), never from a timed test.

use crate::common;

use super::one_at_a_time;
use common::*;
use trestle_lab::bench::{load::LoadOptions, BenchOptions};

#[test]
fn wrk_drives_the_read_endpoints_while_a_survey_processes() {
    let _suite = one_at_a_time();
    assert!(
        std::process::Command::new("wrk")
            .arg("--version")
            .output()
            .is_ok(),
        "wrk is missing: run scripts/bootstrap --test (apt-get install -y wrk)"
    );
    let sim = tempfile::tempdir().unwrap();
    simulate_uav(sim.path(), 12, 4);
    let work = tempfile::tempdir().unwrap();
    let options = BenchOptions {
        input: sim.path().to_path_buf(),
        work: work.path().to_path_buf(),
        variants: vec![("load".into(), test_config(work.path()))],
        detection: trestle_lab::bench::Detections::Truth,
        runs: 1,
        colmap: None,
        load: LoadOptions {
            seconds: 3,
            connections: 8,
        },
        shared: Default::default(),
    };
    let result = tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(trestle_lab::bench::run(&options))
        .unwrap();
    let variant = &result.variants[0];
    assert_eq!(variant.photos, 12);
    let load = variant.load.as_ref().expect("the load variant ran wrk");
    assert!(load.requests > 50, "wrk sent {} requests", load.requests);
    assert_eq!(load.errors.total(), 0, "{:?}", load.errors);
    assert!(load.p50_ms > 0.0 && load.p50_ms <= load.p99_ms && load.p99_ms <= load.max_ms);
    assert_eq!(load.endpoints.len(), 5);
    assert!(
        load.tasks_pending_before > 0,
        "the load ran while the survey was processing"
    );
    // The tablet posted a batch a second beside wrk, and none was refused.
    let uploads = &load.uploads;
    assert!(uploads.batches >= 2, "{uploads:?}");
    assert_eq!(uploads.failed, 0, "{uploads:?}");
    assert!(uploads.p50_ms > 0.0 && uploads.p50_ms <= uploads.max_ms);
    assert!(result.markdown().contains("## Load: wrk"));
}

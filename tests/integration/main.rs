//! The integration tests, one binary: the service in process (tower `oneshot`) and as the real
//! binary on 127.0.0.1:0, the bundled models on real photos, the browser viewer, the fuzz
//! corpus and the house rules. The slow suites that must run alone (crash, load) are
//! `tests/slow`. Shared helpers: `tests/common`.

#[path = "../common/mod.rs"]
mod common;

mod api;
mod auth_matrix;
mod bad_input;
mod bucket;
mod chains;
mod coco_import;
mod detection;
mod failpoints;
mod fuzz_api;
mod fuzz_corpus;
mod generated_client;
mod hostile;
mod house;
mod integrators;
mod matching;
mod openapi_drift;
mod pictures;
mod postgres;
mod processes;
mod resumable;
mod retrieval;
mod viewer;
mod webhooks;

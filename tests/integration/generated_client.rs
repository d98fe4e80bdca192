//! A client generated from the committed spec works: openapi-python-client (installed by
//! `scripts/bootstrap --test` into .deps/clientgen) generates a Python package from
//! openapi/openapi.json, and tests/clients/flow.py drives the README's flow through it against
//! the real binary: an asset and a survey created, photos uploaded, the work waited for, the
//! chains read and the asset exported.

use std::process::Command;

use serde_json::Value;

use crate::common::*;

#[test]
fn a_client_generated_from_the_spec_runs_the_readme_flow() {
    let venv = repo().join(".deps/clientgen");
    let generator = venv.join("bin/openapi-python-client");
    if !generator.exists() {
        eprintln!(
            "skipping: {} is absent (scripts/bootstrap --test installs it)",
            generator.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let generated = Command::new(&generator)
        .arg("generate")
        .arg("--path")
        .arg(repo().join("openapi/openapi.json"))
        .arg("--config")
        .arg(repo().join("tests/clients/openapi-python-client.yml"))
        .args(["--meta", "none", "--output-path"])
        .arg(dir.path().join("client/trestle_client"))
        .output()
        .expect("run openapi-python-client");
    let log = format!(
        "{}{}",
        String::from_utf8_lossy(&generated.stdout),
        String::from_utf8_lossy(&generated.stderr)
    );
    assert!(
        generated.status.success(),
        "the generator refused the spec:\n{log}"
    );
    // Every operation made it into the client: a warning means one was left out.
    assert!(
        !log.contains("WARNING"),
        "the generator left something out:\n{log}"
    );

    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let server = Server::start(&data, &[("TRESTLE_QUEUE__WORKERS", "2")]);
    let photos: Vec<_> = (1..=2)
        .map(|seed| {
            let path = dir.path().join(format!("DJI_000{seed}.JPG"));
            std::fs::write(&path, jpeg(320, 240, seed)).unwrap();
            path
        })
        .collect();
    let run = Command::new(venv.join("bin/python"))
        .arg(repo().join("tests/clients/flow.py"))
        .arg(dir.path().join("client"))
        .arg(&server.base)
        .arg(&server.key)
        .args(&photos)
        .output()
        .expect("run the flow");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "the generated client failed:\n{stdout}\n{}\n{}",
        String::from_utf8_lossy(&run.stderr),
        server.log_tail()
    );
    let out: Value = serde_json::from_str(stdout.lines().last().unwrap_or("")).unwrap();
    assert_eq!(out["uploaded"].as_array().unwrap().len(), 2, "{out}");
    assert_eq!(out["images"], 2, "{out}");
    assert_eq!(out["matched"], 2, "{out}");
    assert_eq!(
        out["file_matches"], true,
        "the photo comes back as uploaded: {out}"
    );
    assert!(out["chains"].as_i64().is_some(), "{out}");
    assert_eq!(out["exported_images"], 2, "{out}");
}

//! The API fuzzed from its own OpenAPI spec: schemathesis (installed by `scripts/bootstrap
//! --test` into .deps/schemathesis) generates requests for every operation against the real
//! binary on 127.0.0.1, with every check it has: no 5xx, every status, header and body as the
//! spec says (tests/fuzz/schemathesis.toml says the one allowance). `make test` runs a short
//! form; `FUZZ_EXAMPLES=100` is the long one.

use crate::common;

use std::process::Command;

use common::*;

#[test]
fn schemathesis_finds_no_5xx_and_no_response_off_the_spec() {
    let bin = repo().join(".deps/schemathesis/bin/schemathesis");
    if !bin.exists() {
        eprintln!(
            "skipping: {} is absent (scripts/bootstrap --test installs it)",
            bin.display()
        );
        return;
    }
    let examples: u32 = std::env::var("FUZZ_EXAMPLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12);
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[("TRESTLE_QUEUE__WORKERS", "1")]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    // Something for the generated ids to find: an asset, a survey, a photo.
    let survey = rt.block_on(server.new_survey());
    rt.block_on(async {
        let r = server
            .upload(survey, &[("p.jpg", &jpeg(64, 48, 1))])
            .await
            .unwrap();
        assert!(r.status().is_success());
    });
    let report = dir.path().join("schemathesis.xml");
    let out = Command::new(&bin)
        .arg("--config-file")
        .arg(repo().join("tests/fuzz/schemathesis.toml"))
        .arg("run")
        .arg(format!("{}/openapi.json", server.base))
        .args(["--checks", "all"])
        // The event stream does not end, so every request to it would run into the timeout;
        // its refusals are tested in integrators.rs.
        .args(["--exclude-path", "/v1/events"])
        .args(["--max-examples", &examples.to_string()])
        .args(["--seed", "1"])
        .args(["--report", "junit", "--report-junit-path"])
        .arg(&report)
        .args(["--header", &format!("Authorization: Bearer {}", server.key)])
        .args(["--request-timeout", "30"])
        .arg("--no-color")
        .current_dir(dir.path())
        .output()
        .expect("run schemathesis");
    let text = String::from_utf8_lossy(&out.stdout);
    let tail: String = text
        .lines()
        .rev()
        .take(60)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect::<Vec<_>>()
        .join("\n");
    eprintln!("{tail}");
    let generated = text
        .lines()
        .find(|l| l.contains(" generated, "))
        .and_then(|l| l.split_whitespace().next()?.parse::<u64>().ok())
        .unwrap_or(0);
    assert!(
        generated >= 300,
        "schemathesis generated only {generated} requests: the run proved little"
    );
    assert!(
        out.status.success(),
        "schemathesis found problems:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

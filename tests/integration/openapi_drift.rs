//! The committed spec (openapi/openapi.json) must match the code. Fix with `make openapi`.

#[test]
fn committed_spec_matches_the_code() {
    let generated = serde_json::to_value(trestle::api::openapi()).unwrap();
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");
    let committed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert!(
        generated == committed,
        "openapi/openapi.json has drifted from the code: run `make openapi` and commit the result"
    );
}

#[test]
fn every_v1_route_declares_a_scope() {
    let spec = serde_json::to_value(trestle::api::openapi()).unwrap();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            if path.starts_with("/v1/") {
                let scope = op["security"][0]["api_key"][0].as_str();
                assert!(scope.is_some(), "{method} {path} declares no scope");
            }
        }
    }
}

fn operations(spec: &serde_json::Value) -> Vec<(String, String, serde_json::Value)> {
    let mut out = Vec::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            out.push((method.clone(), path.clone(), op.clone()));
        }
    }
    out
}

/// What client generators need: a summary per operation, binary bodies as binary strings, the
/// closed sets of strings as enums, the headers clients read, and an example per JSON body.
#[test]
fn the_spec_says_what_generated_clients_need() {
    let spec = serde_json::to_value(trestle::api::openapi()).unwrap();
    for (method, path, op) in operations(&spec) {
        let summary = op["summary"].as_str().unwrap_or_default();
        assert!(!summary.is_empty(), "{method} {path} has no summary");
        assert!(
            op["description"].as_str().is_some(),
            "{method} {path} has no description"
        );
        for (status, response) in op["responses"].as_object().unwrap() {
            for (media, content) in response["content"].as_object().into_iter().flatten() {
                if !media.starts_with("application/json") {
                    assert_eq!(
                        content["schema"]["type"], "string",
                        "{method} {path} {status} {media}: {content}"
                    );
                }
                if media.starts_with("image/") {
                    assert_eq!(content["schema"]["format"], "binary", "{method} {path}");
                }
            }
            assert!(
                response["headers"]["x-request-id"].is_object(),
                "{method} {path} {status} declares no x-request-id"
            );
            if status == "429" || status == "503" {
                assert!(
                    response["headers"]["Retry-After"].is_object(),
                    "{method} {path} {status}"
                );
            }
        }
        if path.ends_with("/file") || path.ends_with(".png") || path.ends_with(".jpg") {
            assert!(
                op["responses"]["304"].is_object(),
                "{method} {path} declares no 304"
            );
            assert!(
                op["responses"]["200"]["headers"]["ETag"].is_object(),
                "{method} {path}"
            );
        }
        if method == "post" && op["security"].is_array() && !path.ends_with("/images") {
            let takes_key = op["parameters"]
                .as_array()
                .into_iter()
                .flatten()
                .any(|p| p["name"] == "Idempotency-Key" && p["in"] == "header");
            assert!(takes_key, "{method} {path} declares no Idempotency-Key");
        }
        if let Some(body) =
            op["requestBody"]["content"]["application/json"]["schema"]["$ref"].as_str()
        {
            let name = body.rsplit('/').next().unwrap();
            assert!(
                spec["components"]["schemas"][name]["example"].is_object(),
                "{method} {path}: its body {name} has no example"
            );
        }
    }
    let schemas = &spec["components"]["schemas"];
    let codes: Vec<&str> = schemas["ErrorDetail"]["properties"]["code"]["enum"]
        .as_array()
        .expect("error codes are an enum")
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    for code in trestle::error::ErrorCode::ALL {
        assert!(
            codes.contains(&code.as_str()),
            "{} not in the enum",
            code.as_str()
        );
    }
    let statuses = schemas["Task"]["properties"]["status"]["enum"]
        .as_array()
        .expect("task statuses");
    assert_eq!(statuses.len(), 5);
    let kinds = schemas["Task"]["properties"]["kind"]["enum"]
        .as_array()
        .expect("task kinds");
    assert!(kinds.iter().any(|k| k == "close_graph"), "{kinds:?}");
}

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

//! The authorization matrix, generated from the route table (the OpenAPI document): every
//! route × {no key, malformed key, revoked key, expired key, wrong scope, another asset's key}.

use crate::common;

use std::time::Duration;

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use common::*;
use serde_json::{json, Value};

struct Fixture {
    chain: i64,
    asset: i64,
    survey: i64,
    image: i64,
    task: i64,
    key: i64,
    /// A matched photo pair of the asset.
    pair: (i64, i64),
    /// A webhook the admin key registered.
    webhook: i64,
}

fn concrete(path: &str, f: &Fixture) -> String {
    // The event stream is asked for the fixture's asset, so that another asset's key is refused.
    if path == "/v1/events" {
        return format!("/v1/events?asset={}", f.asset);
    }
    path.replace("{asset_id}", &f.asset.to_string())
        .replace("{survey_id}", &f.survey.to_string())
        .replace("{image_id}", &f.image.to_string())
        .replace("{task_id}", &f.task.to_string())
        .replace("{key_id}", &f.key.to_string())
        .replace("{chain_id}", &f.chain.to_string())
        .replace("{image_a}", &f.pair.0.to_string())
        .replace("{image_b}", &f.pair.1.to_string())
        .replace("{webhook_id}", &f.webhook.to_string())
}

fn request(method: &Method, template: &str, path: &str, key: Option<&str>) -> Request<Body> {
    let mut builder = Request::builder().method(method.clone()).uri(path);
    if let Some(key) = key {
        builder = builder.header(header::AUTHORIZATION, format!("Bearer {key}"));
    }
    let json_body = match (method.as_str(), template) {
        ("POST", "/v1/assets") => Some(json!({"name": "matrix"})),
        ("PATCH", "/v1/assets/{asset_id}") => Some(json!({"name": "renamed"})),
        ("POST", "/v1/assets/{asset_id}/surveys") => {
            Some(json!({"name": "s", "captured_on": "2026-01-01", "source": "uav"}))
        }
        ("POST", "/v1/keys") => Some(json!({"name": "k", "scopes": ["assets.read"]})),
        ("POST", "/v1/webhooks") => Some(json!({"url": "http://127.0.0.1:9/matrix"})),
        ("POST", "/v1/surveys/{survey_id}/detections") => Some(json!({"images": []})),
        ("PUT", "/v1/images/{image_id}/detections") => Some(json!({"annotations": []})),
        _ => None,
    };
    if let Some(body) = json_body {
        return builder
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body.to_string()))
            .unwrap();
    }
    if template.ends_with("/images") && method == Method::POST {
        let (boundary, body) = multipart(&[("m.jpg", &jpeg(16, 16, 4242))]);
        return builder
            .header(
                header::CONTENT_TYPE,
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(Body::from(body))
            .unwrap();
    }
    builder.body(Body::empty()).unwrap()
}

fn operations(spec: &Value) -> Vec<(Method, String, Option<String>)> {
    let mut ops = Vec::new();
    for (path, item) in spec["paths"].as_object().unwrap() {
        for (name, method) in [
            ("get", Method::GET),
            ("post", Method::POST),
            ("patch", Method::PATCH),
            ("put", Method::PUT),
            ("delete", Method::DELETE),
        ] {
            let Some(op) = item.get(name) else { continue };
            let scope = op["security"][0]["api_key"][0].as_str().map(str::to_string);
            ops.push((method, path.clone(), scope));
        }
    }
    ops
}

#[tokio::test]
async fn every_route_enforces_its_key_scope_and_asset() {
    let app = TestApp::start().await;
    let (asset, survey, _sim) = simulated_asset(&app, 4, 5).await;
    let (other_asset, _) = app.asset_with_survey("B").await;
    let image = app
        .get(&format!("/v1/surveys/{survey}/images"))
        .await
        .json()["items"][0]["id"]
        .as_i64()
        .unwrap();
    let chains = app.get(&format!("/v1/assets/{asset}/chains")).await.json();
    let chain = chains["items"][0]["id"]
        .as_i64()
        .expect("the simulated survey has a chain");
    let task = app.get(&format!("/v1/tasks?asset={asset}")).await.json()["items"][0]["task_id"]
        .as_i64()
        .unwrap();
    let victim = app
        .post(
            "/v1/keys",
            json!({"name": "victim", "scopes": ["assets.read"]}),
        )
        .await
        .json();
    let overlaps = app
        .get(&format!("/v1/assets/{asset}/overlaps"))
        .await
        .json();
    let pair = (
        overlaps["items"][0]["image_a"]
            .as_i64()
            .expect("a matched pair"),
        overlaps["items"][0]["image_b"].as_i64().unwrap(),
    );
    let webhook = app
        .post("/v1/webhooks", json!({"url": "http://127.0.0.1:9/hook"}))
        .await
        .json()["id"]
        .as_i64()
        .expect("a webhook");
    let f = Fixture {
        webhook,
        chain,
        asset,
        survey,
        image,
        task,
        key: victim["id"].as_i64().unwrap(),
        pair,
    };

    let revoked = app
        .post("/v1/keys", json!({"name": "revoked", "scopes": ["*"]}))
        .await
        .json();
    app.call(
        Method::DELETE,
        &format!("/v1/keys/{}", revoked["id"]),
        Some(&app.admin),
        None,
    )
    .await;
    let expiring_at = chrono::Utc::now() + chrono::Duration::milliseconds(1500);
    let expired = app
        .post(
            "/v1/keys",
            json!({"name": "expired", "scopes": ["*"], "expires_at": expiring_at}),
        )
        .await
        .json();
    let other = app.key_with(&["*"], Some(vec![other_asset])).await;
    tokio::time::sleep(Duration::from_millis(1600)).await;

    let spec = serde_json::to_value(trestle::api::openapi()).unwrap();
    let ops = operations(&spec);
    let mut checked = 0;
    for (method, template, scope) in &ops {
        if !template.starts_with("/v1/") {
            assert!(scope.is_none(), "{template} is public");
            continue;
        }
        let scope = scope
            .as_deref()
            .unwrap_or_else(|| panic!("{method} {template} declares no scope"));
        let path = concrete(template, &f);
        let what = format!("{method} {template}");

        let r = app.send(request(method, template, &path, None)).await;
        assert_eq!(
            (r.status, r.code().as_str()),
            (StatusCode::UNAUTHORIZED, "missing_api_key"),
            "{what}: no key"
        );
        let r = app
            .send(request(method, template, &path, Some("trk_not_a_real_key")))
            .await;
        assert_eq!(
            (r.status, r.code().as_str()),
            (StatusCode::UNAUTHORIZED, "invalid_api_key"),
            "{what}: unknown key"
        );
        for (label, key) in [("revoked", &revoked["key"]), ("expired", &expired["key"])] {
            let r = app
                .send(request(method, template, &path, key.as_str()))
                .await;
            assert_eq!(
                (r.status, r.code().as_str()),
                (StatusCode::UNAUTHORIZED, "invalid_api_key"),
                "{what}: {label} key"
            );
        }

        // Every scope but the one the route declares.
        let others: Vec<&str> = [
            "assets.read",
            "assets.write",
            "images.upload",
            "tasks.read",
            "tasks.cancel",
            "keys.admin",
        ]
        .into_iter()
        .filter(|s| *s != scope)
        .collect();
        let wrong = app.key_with(&others, None).await;
        let r = app
            .send(request(method, template, &path, Some(&wrong)))
            .await;
        assert_eq!(
            (r.status, r.code().as_str()),
            (StatusCode::FORBIDDEN, "insufficient_scope"),
            "{what}: wrong scope"
        );

        // A key of another asset, holding every scope.
        let r = app
            .send(request(method, template, &path, Some(&other)))
            .await;
        let owned = [
            "{asset_id}",
            "{survey_id}",
            "{image_id}",
            "{task_id}",
            "{key_id}",
            "{chain_id}",
            "{webhook_id}",
        ]
        .iter()
        .any(|p| template.contains(p))
            || template == "/v1/events";
        if owned {
            assert_eq!(
                r.status,
                StatusCode::NOT_FOUND,
                "{what}: another asset's key sees nothing: {:?}",
                r.json()
            );
        } else if *method == Method::POST {
            assert_eq!(
                (r.status, r.code().as_str()),
                (StatusCode::FORBIDDEN, "asset_restricted"),
                "{what}: restricted key"
            );
        } else {
            assert_eq!(r.status, StatusCode::OK, "{what}");
            let ids: Vec<i64> = r.json()["items"]
                .as_array()
                .unwrap()
                .iter()
                .filter_map(|i| i["asset_id"].as_i64().or(i["id"].as_i64()))
                .collect();
            assert!(
                !ids.contains(&asset) || template == "/v1/keys",
                "{what}: lists only its assets: {ids:?}"
            );
        }
        checked += 1;
    }
    assert!(checked >= 20, "the matrix covered {checked} routes");

    // The right key does get through (reads only: the writes above were all refused).
    for (method, template, _) in ops
        .iter()
        .filter(|(m, t, _)| *m == Method::GET && t.starts_with("/v1/"))
    {
        // The answer's head only: the event stream's body does not end.
        let (status, _) = app
            .head_of(request(
                method,
                template,
                &concrete(template, &f),
                Some(&app.admin),
            ))
            .await;
        assert!(status.is_success(), "{method} {template}: {status}");
    }
    // Nothing was created by a refused request.
    assert_eq!(app.get("/v1/assets").await.json()["total"], 2);
    assert_eq!(
        app.get(&format!("/v1/surveys/{survey}/images"))
            .await
            .json()["total"],
        4
    );
}

#[tokio::test]
async fn a_tablet_key_uploads_to_its_bridge_only() {
    let app = TestApp::start().await;
    let (mine, my_survey) = app.asset_with_survey("Bridge 17").await;
    let (_, their_survey) = app.asset_with_survey("Bridge 18").await;
    let tablet = app
        .key_with(&["images.upload", "assets.read"], Some(vec![mine]))
        .await;
    let photo = jpeg(32, 32, 5);
    assert_eq!(
        app.upload_as(&tablet, my_survey, &[("a.jpg", &photo)])
            .await
            .status,
        StatusCode::CREATED
    );
    let r = app
        .upload_as(&tablet, their_survey, &[("a.jpg", &photo)])
        .await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::NOT_FOUND, "survey_not_found")
    );
    let listed = app
        .call(Method::GET, "/v1/assets", Some(&tablet), None)
        .await
        .json();
    assert_eq!(listed["total"], 1);
    assert_eq!(listed["items"][0]["id"], mine);
    // It cannot mint a wider key.
    let tablet_admin = app
        .key_with(&["keys.admin", "assets.read"], Some(vec![mine]))
        .await;
    let r = app
        .call(
            Method::POST,
            "/v1/keys",
            Some(&tablet_admin),
            Some(json!({"name": "x", "scopes": ["assets.read"]})),
        )
        .await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::FORBIDDEN, "asset_restricted")
    );
}

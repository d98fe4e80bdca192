//! Webhooks: events POSTed to a receiver from the durable queue, signed with HMAC-SHA256 over
//! the timestamp and the body, retried with backoff after a failed answer, every attempt in the
//! delivery log; and their bad input refused with nothing stored.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::http::{HeaderMap, Method, StatusCode};
use hmac::{Hmac, Mac};
use serde_json::{json, Value};

use crate::common::*;

/// One call the receiver got: its headers and body.
type Call = (HeaderMap, Vec<u8>);

#[derive(Clone, Default)]
struct Received {
    calls: Arc<Mutex<Vec<Call>>>,
}

/// A receiver on 127.0.0.1 that answers 500 to its first call and 200 after.
async fn receiver() -> (String, Received) {
    let got = Received::default();
    let state = got.clone();
    let app = axum::Router::new().route(
        "/hook",
        axum::routing::post(move |headers: HeaderMap, body: axum::body::Bytes| {
            let state = state.clone();
            async move {
                let mut calls = state.calls.lock().unwrap();
                calls.push((headers, body.to_vec()));
                if calls.len() == 1 {
                    StatusCode::INTERNAL_SERVER_ERROR
                } else {
                    StatusCode::OK
                }
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (format!("http://{addr}/hook"), got)
}

fn verify(secret: &str, headers: &HeaderMap, body: &[u8]) -> bool {
    let sig = headers["trestle-signature"].to_str().unwrap();
    let (t, v1) = sig.split_once(',').unwrap();
    let (t, v1) = (
        t.strip_prefix("t=").unwrap(),
        v1.strip_prefix("v1=").unwrap(),
    );
    let mut mac = Hmac::<sha2::Sha256>::new_from_slice(secret.as_bytes()).unwrap();
    mac.update(format!("{t}.").as_bytes());
    mac.update(body);
    mac.verify_slice(&hex::decode(v1).unwrap()).is_ok()
}

#[tokio::test]
async fn events_reach_a_webhook_signed_and_a_failed_delivery_is_tried_again() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge 17").await;
    let (other, other_survey) = app.asset_with_survey("Bridge 18").await;
    let (url, got) = receiver().await;
    let created = app
        .post(
            "/v1/webhooks",
            json!({"url": url, "asset_id": asset, "events": ["asset", "task"]}),
        )
        .await;
    assert_eq!(created.status, StatusCode::CREATED, "{:?}", created.json());
    let hook = created.json();
    let secret = hook["secret"].as_str().unwrap().to_string();
    assert!(secret.starts_with("whsec_"));
    let listed = app.get("/v1/webhooks").await.json();
    assert_eq!(listed["total"], 1);
    assert!(
        !listed.to_string().contains(&secret),
        "secrets are never listed"
    );

    assert!(app
        .upload(survey, &[("a.jpg", &jpeg(64, 48, 1))])
        .await
        .status
        .is_success());
    assert!(app
        .upload(other_survey, &[("b.jpg", &jpeg(64, 48, 2))])
        .await
        .status
        .is_success());
    let bodies = |got: &Received| -> Vec<(HeaderMap, Value, Vec<u8>)> {
        got.calls
            .lock()
            .unwrap()
            .iter()
            .map(|(h, b)| (h.clone(), serde_json::from_slice(b).unwrap(), b.clone()))
            .collect()
    };
    let deadline = std::time::Instant::now() + Duration::from_secs(240);
    loop {
        let quiet = bodies(&got)
            .iter()
            .any(|(_, b, _)| b["event"] == "asset" && b["data"]["change"] == "quiet");
        if quiet {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no quiet event delivered"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let calls = bodies(&got);
    for (headers, body, raw) in &calls {
        assert!(
            verify(&secret, headers, raw),
            "signed with the secret: {body}"
        );
        assert_eq!(headers["trestle-event-id"], body["id"].to_string().as_str());
        assert_eq!(body["data"]["asset_id"], asset, "only its asset: {body}");
        assert!(
            body["event"] == "asset" || body["event"] == "task",
            "only its kinds: {body}"
        );
        assert_ne!(
            body["data"]["kind"], "deliver",
            "not told of its own deliveries"
        );
    }
    assert!(
        !verify("whsec_other", &calls[0].0, &calls[0].2),
        "a wrong secret does not verify"
    );
    // The first call was answered 500 and that event was delivered again.
    let first = calls[0].1["id"].as_i64().unwrap();
    assert_eq!(
        calls.iter().filter(|(_, b, _)| b["id"] == first).count(),
        2,
        "retried once"
    );
    let id = hook["id"].as_i64().unwrap();
    let log = app
        .get(&format!("/v1/webhooks/{id}/deliveries"))
        .await
        .json();
    let tries: Vec<(i64, Option<i64>)> = log["items"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|d| d["event_id"] == first)
        .map(|d| (d["attempt"].as_i64().unwrap(), d["status"].as_i64()))
        .collect();
    assert_eq!(
        tries,
        [(2, Some(200)), (1, Some(500))],
        "newest first: {log}"
    );
    let ingest = calls
        .iter()
        .filter(|(_, b, _)| b["event"] == "task" && b["data"]["kind"] == "ingest")
        .count();
    assert!(ingest >= 3, "the ingest task's changes: {ingest}");
    let _ = other;

    // Deleted: nothing more is delivered.
    let gone = app
        .call(
            Method::DELETE,
            &format!("/v1/webhooks/{id}"),
            Some(&app.admin),
            None,
        )
        .await;
    assert_eq!(gone.status, StatusCode::NO_CONTENT);
    let before = got.calls.lock().unwrap().len();
    app.call(
        Method::PATCH,
        &format!("/v1/assets/{asset}"),
        Some(&app.admin),
        Some(json!({"name": "Bridge 17a"})),
    )
    .await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(got.calls.lock().unwrap().len(), before);
    assert_eq!(
        app.get(&format!("/v1/webhooks/{id}/deliveries"))
            .await
            .code(),
        "webhook_not_found"
    );
}

#[tokio::test]
async fn a_bad_webhook_is_refused_and_nothing_is_registered() {
    let app = TestApp::start_with(|c| c.queue.workers = 0).await;
    let (asset, _) = app.asset_with_survey("Bridge 17").await;
    for (body, code) in [
        (json!({"url": "ftp://example.org/x"}), "invalid_parameter"),
        (json!({"url": "http://"}), "invalid_parameter"),
        (json!({"url": "not a url"}), "invalid_parameter"),
        (
            json!({"url": format!("http://h/{}", "x".repeat(2000))}),
            "invalid_parameter",
        ),
        (
            json!({"url": "http://127.0.0.1:9/h", "events": []}),
            "invalid_parameter",
        ),
        (
            json!({"url": "http://127.0.0.1:9/h", "events": ["photo"]}),
            "invalid_json",
        ),
        (
            json!({"url": "http://127.0.0.1:9/h", "asset_id": 999}),
            "asset_not_found",
        ),
        (
            json!({"url": "http://127.0.0.1:9/h", "secret": "mine"}),
            "invalid_json",
        ),
    ] {
        let r = app.post("/v1/webhooks", body.clone()).await;
        assert_eq!(r.code(), code, "{body}: {:?}", r.json());
    }
    let tablet = app
        .key_with(&["assets.write", "assets.read"], Some(vec![asset]))
        .await;
    let r = app
        .call(
            Method::POST,
            "/v1/webhooks",
            Some(&tablet),
            Some(json!({"url": "http://127.0.0.1:9/h"})),
        )
        .await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::FORBIDDEN, "asset_restricted")
    );
    assert_eq!(
        app.get("/v1/webhooks").await.json()["total"],
        0,
        "nothing registered"
    );
    // A restricted key registers one for its asset, and sees only such.
    let mine = app
        .call(
            Method::POST,
            "/v1/webhooks",
            Some(&tablet),
            Some(json!({"url": "https://example.org/h", "asset_id": asset})),
        )
        .await;
    assert_eq!(mine.status, StatusCode::CREATED);
    app.post("/v1/webhooks", json!({"url": "http://127.0.0.1:9/all"}))
        .await;
    let seen = app
        .call(Method::GET, "/v1/webhooks", Some(&tablet), None)
        .await
        .json();
    assert_eq!(seen["total"], 1, "{seen}");
    assert_eq!(app.get("/v1/webhooks").await.json()["total"], 2);
}

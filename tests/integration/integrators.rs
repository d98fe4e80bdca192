//! What integrators and browser frontends rely on beyond the resources: `Idempotency-Key` on
//! POSTs, CORS for the configured origins, and one access log line per request.

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use serde_json::{json, Value};

use crate::common::*;
use trestle::store::idempotency::{self, Claim};

async fn post_with_key(app: &TestApp, api_key: &str, uri: &str, idem: &str, body: Value) -> Reply {
    // As bytes: a key with non-ASCII characters must reach the server to be refused there.
    let idem = header::HeaderValue::from_bytes(idem.as_bytes()).unwrap();
    app.send(
        Request::builder()
            .method(Method::POST)
            .uri(uri)
            .header(header::AUTHORIZATION, format!("Bearer {api_key}"))
            .header(header::CONTENT_TYPE, "application/json")
            .header("idempotency-key", idem)
            .body(Body::from(body.to_string()))
            .unwrap(),
    )
    .await
}

async fn asset_count(app: &TestApp) -> i64 {
    app.get("/v1/assets").await.json()["total"]
        .as_i64()
        .unwrap()
}

#[tokio::test]
async fn a_retried_post_with_its_idempotency_key_is_answered_once() {
    let app = TestApp::start().await;
    let admin = app.admin.clone();
    let first = post_with_key(
        &app,
        &admin,
        "/v1/assets",
        "retry-1",
        json!({"name": "Bridge 1"}),
    )
    .await;
    assert_eq!(first.status, StatusCode::CREATED);
    assert!(first.headers.get("idempotent-replayed").is_none());
    let again = post_with_key(
        &app,
        &admin,
        "/v1/assets",
        "retry-1",
        json!({"name": "Bridge 1"}),
    )
    .await;
    assert_eq!(again.status, StatusCode::CREATED);
    assert_eq!(again.json(), first.json(), "the first answer, again");
    assert_eq!(again.headers["idempotent-replayed"], "true");
    assert_eq!(
        again.headers[header::CONTENT_TYPE],
        first.headers[header::CONTENT_TYPE]
    );
    assert_eq!(asset_count(&app).await, 1, "created once");

    // The same key with another body is refused, and nothing is created.
    let other = post_with_key(
        &app,
        &admin,
        "/v1/assets",
        "retry-1",
        json!({"name": "Bridge 2"}),
    )
    .await;
    assert_eq!(other.status, StatusCode::CONFLICT);
    assert_eq!(other.code(), "idempotency_key_reused");
    assert_eq!(asset_count(&app).await, 1);

    // Keys are per API key: another key's same Idempotency-Key is another request.
    let tablet = app.key_with(&["assets.write", "assets.read"], None).await;
    let theirs = post_with_key(
        &app,
        &tablet,
        "/v1/assets",
        "retry-1",
        json!({"name": "Bridge 1"}),
    )
    .await;
    assert_eq!(theirs.status, StatusCode::CREATED);
    assert_ne!(theirs.json()["id"], first.json()["id"]);
    assert_eq!(asset_count(&app).await, 2);

    // A refusal is an answer too: kept and given again.
    let asset = first.json()["id"].as_i64().unwrap();
    let uri = format!("/v1/assets/{asset}/surveys");
    let bad = json!({"name": "", "captured_on": "2024-05-01", "source": "uav"});
    let refused = post_with_key(&app, &admin, &uri, "survey-1", bad.clone()).await;
    assert_eq!(refused.status, StatusCode::BAD_REQUEST);
    let refused_again = post_with_key(&app, &admin, &uri, "survey-1", bad).await;
    assert_eq!(refused_again.status, StatusCode::BAD_REQUEST);
    assert_eq!(refused_again.headers["idempotent-replayed"], "true");
    assert_eq!(
        refused_again.json()["error"]["code"],
        refused.json()["error"]["code"]
    );
}

#[tokio::test]
async fn a_bad_idempotency_key_is_refused_and_nothing_is_stored() {
    let app = TestApp::start().await;
    let admin = app.admin.clone();
    for bad in ["two words".to_string(), "k".repeat(256), "clé".to_string()] {
        let r = post_with_key(&app, &admin, "/v1/assets", &bad, json!({"name": "Bridge"})).await;
        assert_eq!(r.status, StatusCode::BAD_REQUEST, "{bad}");
        assert_eq!(r.code(), "invalid_idempotency_key", "{bad}");
    }
    assert_eq!(asset_count(&app).await, 0);
    // Without a valid API key the handler answers (401), and nothing is kept for the key.
    let r = post_with_key(
        &app,
        "trk_nope",
        "/v1/assets",
        "anon-1",
        json!({"name": "Bridge"}),
    )
    .await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED);
    let r = post_with_key(
        &app,
        &admin,
        "/v1/assets",
        "anon-1",
        json!({"name": "Bridge"}),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED);
}

#[tokio::test]
async fn a_key_whose_first_request_still_runs_is_refused_until_it_answers_or_is_abandoned() {
    let app = TestApp::start().await;
    let db = &app.service.state.app.db;
    // Times near now: the service's own sweep forgets what is a day old.
    let t0 = trestle::store::now_ms();
    let claim = |at: i64, abandoned_before: i64| {
        idempotency::claim(
            db,
            1,
            "k",
            "hash-a",
            t0 + at,
            t0 - 86_400_000,
            t0 + abandoned_before,
        )
    };
    assert_eq!(claim(1_000, 0).await.unwrap(), Claim::New);
    assert_eq!(claim(2_000, 0).await.unwrap(), Claim::InFlight);
    // Released (the request failed on the server's side): a retry runs again.
    idempotency::release(db, 1, "k").await.unwrap();
    assert_eq!(claim(3_000, 0).await.unwrap(), Claim::New);
    // Abandoned (a crash): taken over once older than the deadline.
    assert_eq!(claim(4_000, 3_500).await.unwrap(), Claim::New);
    idempotency::answer(db, 1, "k", 201, Some("application/json"), b"{}")
        .await
        .unwrap();
    match claim(5_000, 4_500).await.unwrap() {
        Claim::Answered(a) => {
            assert_eq!((a.status, a.request_hash.as_str()), (201, "hash-a"));
            assert_eq!(a.body, b"{}");
        }
        other => panic!("{other:?}"),
    }
    // Expired: forgotten.
    assert_eq!(idempotency::sweep(db, t0 + 10_000).await.unwrap(), 1);
    assert_eq!(claim(11_000, 0).await.unwrap(), Claim::New);
}

const ORIGIN: &str = "https://inspect.example.org";

#[tokio::test]
async fn browser_pages_on_an_allowed_origin_may_call_the_api() {
    let app = TestApp::start_with(|c| c.cors.allowed_origins = vec![ORIGIN.into()]).await;
    let preflight = app
        .send(
            Request::builder()
                .method(Method::OPTIONS)
                .uri("/v1/assets")
                .header(header::ORIGIN, ORIGIN)
                .header(header::ACCESS_CONTROL_REQUEST_METHOD, "POST")
                .header(
                    header::ACCESS_CONTROL_REQUEST_HEADERS,
                    "authorization,content-type,idempotency-key",
                )
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert!(preflight.status.is_success(), "{:?}", preflight.status);
    assert_eq!(
        preflight.headers[header::ACCESS_CONTROL_ALLOW_ORIGIN],
        ORIGIN
    );
    let allowed = preflight.headers[header::ACCESS_CONTROL_ALLOW_HEADERS]
        .to_str()
        .unwrap()
        .to_lowercase();
    assert!(
        allowed.contains("idempotency-key") && allowed.contains("authorization"),
        "{allowed}"
    );

    let get = |origin: &'static str| {
        Request::builder()
            .uri("/v1/assets")
            .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
            .header(header::ORIGIN, origin)
            .body(Body::empty())
            .unwrap()
    };
    let ok = app.send(get(ORIGIN)).await;
    assert_eq!(ok.status, StatusCode::OK);
    assert_eq!(ok.headers[header::ACCESS_CONTROL_ALLOW_ORIGIN], ORIGIN);
    let exposed = ok.headers[header::ACCESS_CONTROL_EXPOSE_HEADERS]
        .to_str()
        .unwrap()
        .to_lowercase();
    assert!(
        exposed.contains("x-request-id") && exposed.contains("etag"),
        "{exposed}"
    );
    let elsewhere = app.send(get("https://elsewhere.example.com")).await;
    assert!(elsewhere
        .headers
        .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
        .is_none());

    // No origins configured (the default): no CORS headers at all.
    let plain = TestApp::start().await;
    let r = plain
        .send(
            Request::builder()
                .uri("/v1/assets")
                .header(header::AUTHORIZATION, format!("Bearer {}", plain.admin))
                .header(header::ORIGIN, ORIGIN)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert!(r.headers.get(header::ACCESS_CONTROL_ALLOW_ORIGIN).is_none());
}

#[tokio::test]
async fn an_origin_that_is_not_one_is_refused_at_start_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = test_config(dir.path());
    config.cors.allowed_origins = vec!["inspect.example.org".into()];
    let err = trestle::Service::start(config)
        .await
        .err()
        .expect("refused");
    assert!(err.to_string().contains("inspect.example.org"), "{err}");
}

#[tokio::test]
async fn every_request_leaves_one_access_line_with_its_request_id() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(
        dir.path(),
        &[
            ("RUST_LOG", "warn,trestle::access=info"),
            ("TRESTLE_LOG_JSON", "true"),
        ],
    );
    let r = client()
        .get(server.url("/v1/assets"))
        .bearer_auth(&server.key)
        .header("x-request-id", "access-line-1")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let missing = client()
        .get(server.url("/v1/images/999"))
        .bearer_auth(&server.key)
        .header("x-request-id", "access-line-2")
        .send()
        .await
        .unwrap();
    assert_eq!(missing.status().as_u16(), 404);
    let mut lines = Vec::new();
    for _ in 0..50 {
        let log = std::fs::read_to_string(dir.path().join("server.log")).unwrap_or_default();
        lines = log
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .filter(|l| l["target"] == "trestle::access")
            .collect();
        if lines.len() >= 2 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let line = |id: &str| {
        let found: Vec<&Value> = lines.iter().filter(|l| l["request_id"] == id).collect();
        assert_eq!(found.len(), 1, "one line for {id}: {lines:?}");
        found[0].clone()
    };
    let ok = line("access-line-1");
    assert_eq!(ok["status"], 200);
    assert_eq!(ok["method"], "GET");
    assert_eq!(ok["path"], "/v1/assets");
    assert!(ok["ms"].is_u64());
    assert_eq!(line("access-line-2")["status"], 404);
}

async fn patch_asset(app: &TestApp, id: i64, if_match: Option<&str>, body: Value) -> Reply {
    let mut builder = Request::builder()
        .method(Method::PATCH)
        .uri(format!("/v1/assets/{id}"))
        .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
        .header(header::CONTENT_TYPE, "application/json");
    if let Some(tag) = if_match {
        builder = builder.header(header::IF_MATCH, tag);
    }
    app.send(builder.body(Body::from(body.to_string())).unwrap())
        .await
}

#[tokio::test]
async fn a_patch_with_if_match_goes_through_only_onto_the_version_it_read() {
    let app = TestApp::start().await;
    let id = app.new_asset("Bridge 17").await;
    let read = app.get(&format!("/v1/assets/{id}")).await;
    let first = read.headers[header::ETAG].to_str().unwrap().to_string();
    let unchanged = app
        .send(
            Request::builder()
                .uri(format!("/v1/assets/{id}"))
                .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
                .header(header::IF_NONE_MATCH, &first)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(unchanged.status, StatusCode::NOT_MODIFIED);

    let changed = patch_asset(&app, id, Some(&first), json!({"description": "north pier"})).await;
    assert_eq!(changed.status, StatusCode::OK);
    let second = changed.headers[header::ETAG].to_str().unwrap().to_string();
    assert_ne!(second, first);
    assert_eq!(
        app.get(&format!("/v1/assets/{id}")).await.headers[header::ETAG],
        second.as_str()
    );

    // Another client still holding the first version is refused, and changes nothing.
    let stale = patch_asset(&app, id, Some(&first), json!({"name": "Bridge 18"})).await;
    assert_eq!(stale.status, StatusCode::PRECONDITION_FAILED);
    assert_eq!(stale.code(), "precondition_failed");
    let now = app.get(&format!("/v1/assets/{id}")).await.json();
    assert_eq!(
        (now["name"].as_str(), now["description"].as_str()),
        (Some("Bridge 17"), Some("north pier"))
    );

    assert_eq!(
        patch_asset(&app, id, Some("*"), json!({"name": "Bridge 18"}))
            .await
            .status,
        StatusCode::OK
    );
    assert_eq!(
        patch_asset(&app, id, None, json!({"name": "Bridge 19"}))
            .await
            .status,
        StatusCode::OK
    );
    assert_eq!(
        patch_asset(&app, 999, Some("*"), json!({"name": "x"}))
            .await
            .code(),
        "asset_not_found"
    );
}

/// The `Link: rel=next` URL of a reply, relative to the server.
fn next_link(reply: &Reply) -> Option<String> {
    let link = reply.headers.get(header::LINK)?.to_str().ok()?;
    assert!(link.ends_with("; rel=\"next\""), "{link}");
    Some(link.split('>').next()?.trim_start_matches('<').to_string())
}

#[tokio::test]
async fn tasks_are_paged_by_cursor_without_repeats_while_the_list_grows() {
    let app = TestApp::start_with(|c| c.queue.workers = 0).await;
    let asset = app.new_asset("Bridge").await;
    for n in 0..5 {
        let survey = app
            .post(
                &format!("/v1/assets/{asset}/surveys"),
                json!({"name": format!("s{n}"), "captured_on": "2024-05-01", "source": "uav"}),
            )
            .await
            .json()["id"]
            .as_i64()
            .unwrap();
        assert!(app
            .upload(survey, &[(&format!("p{n}.jpg"), &jpeg(64, 48, n))])
            .await
            .status
            .is_success());
    }
    let first = app.get("/v1/tasks?limit=2").await;
    let mut seen: Vec<i64> = first.json()["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["task_id"].as_i64().unwrap())
        .collect();
    let mut next = next_link(&first).expect("a full page links the next");
    // New work arrives between pages: offsets would now repeat a task; the cursor does not.
    let survey = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": "late", "captured_on": "2024-06-01", "source": "uav"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    assert!(app
        .upload(survey, &[("late.jpg", &jpeg(64, 48, 9))])
        .await
        .status
        .is_success());
    loop {
        let page = app.get(&next).await;
        assert_eq!(page.status, StatusCode::OK, "{next}");
        seen.extend(
            page.json()["items"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t["task_id"].as_i64().unwrap()),
        );
        match next_link(&page) {
            Some(n) => next = n,
            None => break,
        }
    }
    let mut sorted = seen.clone();
    sorted.sort_unstable_by(|a, b| b.cmp(a));
    sorted.dedup();
    assert_eq!(seen, sorted, "newest first, each once");
    assert_eq!(
        seen.len(),
        5,
        "the five tasks there when paging began: {seen:?}"
    );
    assert_eq!(
        app.get("/v1/tasks?after=3&offset=1").await.code(),
        "invalid_parameter"
    );
    assert_eq!(
        app.get("/v1/tasks?after=0").await.code(),
        "invalid_parameter"
    );
}

/// Follows `Link: rel=next` from `first` to the end: the ids of every page, in order, with
/// `between` run after the first page.
async fn follow(app: &TestApp, first: &str, between: impl AsyncFnOnce()) -> Vec<i64> {
    let ids = |page: &Reply| -> Vec<i64> {
        page.json()["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|i| i["id"].as_i64().unwrap())
            .collect()
    };
    let page = app.get(first).await;
    assert_eq!(page.status, StatusCode::OK, "{first}");
    let mut seen = ids(&page);
    let mut next = next_link(&page);
    between().await;
    while let Some(uri) = next {
        let page = app.get(&uri).await;
        assert_eq!(page.status, StatusCode::OK, "{uri}");
        seen.extend(ids(&page));
        next = next_link(&page);
    }
    seen
}

#[tokio::test]
async fn photos_surveys_and_assets_are_paged_by_cursor_while_they_change() {
    let app = TestApp::start_with(|c| c.queue.workers = 0).await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let mut photos = Vec::new();
    for n in 0..5 {
        let up = app
            .upload(survey, &[(&format!("p{n}.jpg"), &jpeg(64, 48, n))])
            .await;
        photos.push(up.json()["files"][0]["image_id"].as_i64().unwrap());
    }
    // While a frontend pages the survey, a photo it has already seen is deleted and a new one
    // arrives: with offsets the next page would skip one; by cursor every photo comes once.
    let uri = format!("/v1/surveys/{survey}/images?limit=2");
    let seen = follow(&app, &uri, async || {
        let uri = format!("/v1/images/{}", photos[0]);
        let gone = app.call(Method::DELETE, &uri, Some(&app.admin), None).await;
        assert_eq!(gone.status, StatusCode::ACCEPTED, "{:?}", gone.json());
        let late = app.upload(survey, &[("late.jpg", &jpeg(64, 48, 9))]).await;
        photos.push(late.json()["files"][0]["image_id"].as_i64().unwrap());
    })
    .await;
    assert_eq!(seen, photos, "each photo once, in upload order");

    // Surveys page in capture-date order; the cursor is a survey of this asset.
    let mut surveys = vec![survey];
    for date in ["2021-03-01", "2023-07-01"] {
        let s = app
            .post(
                &format!("/v1/assets/{asset}/surveys"),
                json!({"name": date, "captured_on": date, "source": "manual"}),
            )
            .await;
        surveys.push(s.json()["id"].as_i64().unwrap());
    }
    let all = app
        .get(&format!("/v1/assets/{asset}/surveys?limit=100"))
        .await;
    let by_date: Vec<i64> = all.json()["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["id"].as_i64().unwrap())
        .collect();
    assert!(
        next_link(&all).is_none(),
        "a page that is not full has no next"
    );
    let uri = format!("/v1/assets/{asset}/surveys?limit=1");
    assert_eq!(follow(&app, &uri, async || {}).await, by_date);
    let other = app.new_asset("Other").await;
    let (_, foreign) = app.asset_with_survey("Third").await;
    let refused = app
        .get(&format!("/v1/assets/{other}/surveys?after={foreign}"))
        .await;
    assert_eq!(
        (refused.status, refused.code().as_str()),
        (StatusCode::BAD_REQUEST, "invalid_parameter")
    );

    let assets = follow(&app, "/v1/assets?limit=2", async || {}).await;
    assert_eq!(assets.len(), 3, "{assets:?}");
    assert!(assets.windows(2).all(|w| w[0] < w[1]));
    for bad in ["/v1/assets?after=1&offset=2", "/v1/assets?after=0"] {
        assert_eq!(app.get(bad).await.code(), "invalid_parameter", "{bad}");
    }
}

/// Reads Server-Sent Events off a response body as they come.
struct EventStream {
    body: axum::body::BodyDataStream,
    buffer: String,
}

#[derive(Debug, Clone)]
struct Sse {
    id: i64,
    event: String,
    data: Value,
}

impl EventStream {
    async fn open(
        app: &TestApp,
        key: &str,
        uri: &str,
        last_id: Option<&str>,
    ) -> Result<Self, Reply> {
        let mut builder = Request::builder()
            .uri(uri)
            .header(header::AUTHORIZATION, format!("Bearer {key}"));
        if let Some(id) = last_id {
            builder = builder.header("last-event-id", id);
        }
        let request = builder.body(Body::empty()).unwrap();
        let response = tower::ServiceExt::oneshot(app.router.clone(), request)
            .await
            .unwrap();
        if response.status() != StatusCode::OK {
            let status = response.status();
            let headers = response.headers().clone();
            let body = http_body_util::BodyExt::collect(response.into_body())
                .await
                .unwrap()
                .to_bytes()
                .to_vec();
            return Err(Reply {
                status,
                headers,
                body,
            });
        }
        assert_eq!(
            response.headers()[header::CONTENT_TYPE],
            "text/event-stream"
        );
        Ok(Self {
            body: response.into_body().into_data_stream(),
            buffer: String::new(),
        })
    }

    /// The next event, or None if none comes within `wait`.
    async fn next(&mut self, wait: std::time::Duration) -> Option<Sse> {
        let until = tokio::time::Instant::now() + wait;
        loop {
            if let Some(end) = self.buffer.find("\n\n") {
                let frame: String = self.buffer.drain(..end + 2).collect();
                let (mut id, mut event, mut data) = (None, None, None);
                for line in frame.lines() {
                    if let Some(v) = line.strip_prefix("id:") {
                        id = v.trim().parse().ok();
                    } else if let Some(v) = line.strip_prefix("event:") {
                        event = Some(v.trim().to_string());
                    } else if let Some(v) = line.strip_prefix("data:") {
                        data = serde_json::from_str(v.trim()).ok();
                    }
                }
                match (id, event, data) {
                    (Some(id), Some(event), Some(data)) => return Some(Sse { id, event, data }),
                    _ => continue, // a keep-alive comment
                }
            }
            let chunk =
                tokio::time::timeout_at(until, futures_util::StreamExt::next(&mut self.body))
                    .await
                    .ok()??
                    .ok()?;
            self.buffer.push_str(&String::from_utf8_lossy(&chunk));
        }
    }
}

#[tokio::test]
async fn changes_stream_as_server_sent_events_and_a_broken_stream_resumes() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge 17").await;
    let admin = app.admin.clone();
    let uri = format!("/v1/events?asset={asset}&after=0");
    let mut stream = EventStream::open(&app, &admin, &uri, None).await.unwrap();
    assert!(app
        .upload(survey, &[("a.jpg", &jpeg(64, 48, 1))])
        .await
        .status
        .is_success());
    let mut seen = Vec::new();
    let quiet = loop {
        let e = stream
            .next(std::time::Duration::from_secs(240))
            .await
            .unwrap_or_else(|| panic!("no quiet event; saw {seen:?}"));
        seen.push(e.clone());
        if e.event == "asset" && e.data["change"] == "quiet" {
            break e;
        }
    };
    // When the stream says the asset is quiet, it is.
    let progress = app
        .get(&format!("/v1/assets/{asset}/progress"))
        .await
        .json();
    assert_eq!(progress["tasks_pending"], 0, "{progress}");
    assert_eq!(progress["chains_up_to_date"], true);
    assert_eq!(quiet.data["asset_id"], asset);
    assert!(seen.windows(2).all(|w| w[0].id < w[1].id), "ids grow");
    assert!(
        seen.iter().all(|e| e.data["asset_id"] == asset),
        "only this asset's"
    );
    assert_eq!(
        (seen[0].event.as_str(), &seen[0].data["change"]),
        ("asset", &json!("created"))
    );
    assert_eq!(
        (seen[1].event.as_str(), &seen[1].data["change"]),
        ("survey", &json!("created"))
    );
    // The photo's ingest task, from enqueued to succeeded, in order.
    let ingest: Vec<&str> = seen
        .iter()
        .filter(|e| e.event == "task" && e.data["kind"] == "ingest")
        .map(|e| e.data["status"].as_str().unwrap())
        .collect();
    assert_eq!(ingest, ["enqueued", "processing", "succeeded"], "{seen:?}");
    assert!(seen
        .iter()
        .any(|e| e.data["kind"] == "chains" && e.data["status"] == "succeeded"));

    // A stream that broke off resumes after the last event it got, with nothing lost.
    let mut resumed = EventStream::open(
        &app,
        &admin,
        &format!("/v1/events?asset={asset}"),
        Some(&seen[2].id.to_string()),
    )
    .await
    .unwrap();
    let next = resumed
        .next(std::time::Duration::from_secs(10))
        .await
        .expect("the events after it");
    assert_eq!(next.id, seen[3].id);
    assert_eq!(next.data, seen[3].data);
    // Without a cursor a stream starts with the next change.
    let mut fresh = EventStream::open(&app, &admin, "/v1/events", None)
        .await
        .unwrap();
    assert!(fresh
        .next(std::time::Duration::from_millis(800))
        .await
        .is_none());
    app.post("/v1/assets", json!({"name": "Bridge 18"})).await;
    let created = fresh
        .next(std::time::Duration::from_secs(10))
        .await
        .expect("the new asset");
    assert_eq!(
        (created.event.as_str(), &created.data["change"]),
        ("asset", &json!("created"))
    );
}

#[tokio::test]
async fn a_restricted_key_hears_only_its_assets_and_a_bad_cursor_is_refused() {
    let app = TestApp::start().await;
    let (mine, _) = app.asset_with_survey("Bridge 17").await;
    let (theirs, _) = app.asset_with_survey("Bridge 18").await;
    let tablet = app.key_with(&["assets.read"], Some(vec![mine])).await;
    let mut stream = EventStream::open(&app, &tablet, "/v1/events?after=0", None)
        .await
        .unwrap();
    let mut heard = Vec::new();
    while let Some(e) = stream.next(std::time::Duration::from_millis(800)).await {
        heard.push(e);
    }
    assert!(!heard.is_empty());
    assert!(
        heard.iter().all(|e| e.data["asset_id"] == mine),
        "{heard:?}"
    );
    let refused = EventStream::open(&app, &tablet, &format!("/v1/events?asset={theirs}"), None)
        .await
        .err()
        .expect("another asset");
    assert_eq!(refused.status, StatusCode::NOT_FOUND);
    for bad in ["abc", "-1"] {
        let r = EventStream::open(&app, &app.admin, "/v1/events", Some(bad))
            .await
            .err()
            .expect(bad);
        assert_eq!(
            (r.status, r.code().as_str()),
            (StatusCode::BAD_REQUEST, "invalid_parameter"),
            "{bad}"
        );
    }
    let r = EventStream::open(&app, &app.admin, "/v1/events?after=-5", None)
        .await
        .err()
        .expect("negative");
    assert_eq!(r.status, StatusCode::BAD_REQUEST);
}

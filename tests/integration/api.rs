//! Every endpoint's happy path and its errors, in process.

use crate::common;

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use common::*;
use serde_json::json;

#[tokio::test]
async fn assets_crud_and_pagination() {
    let app = TestApp::start().await;
    for n in 0..3 {
        let r = app
            .post(
                "/v1/assets",
                json!({"name": format!("Bridge {n}"), "description": "pier"}),
            )
            .await;
        assert_eq!(r.status, StatusCode::CREATED);
    }
    let page = app.get("/v1/assets?limit=2&offset=1").await;
    assert_eq!(page.status, StatusCode::OK);
    let body = page.json();
    assert_eq!(body["total"], 3);
    assert_eq!(body["items"].as_array().unwrap().len(), 2);
    assert_eq!(body["items"][0]["name"], "Bridge 1");

    let patched = app
        .call(
            Method::PATCH,
            "/v1/assets/1",
            Some(&app.admin),
            Some(json!({"name": "Bridge 17", "description": null})),
        )
        .await;
    assert_eq!(patched.status, StatusCode::OK);
    assert_eq!(patched.json()["name"], "Bridge 17");
    assert!(patched.json()["description"].is_null());
    let kept = app
        .call(
            Method::PATCH,
            "/v1/assets/2",
            Some(&app.admin),
            Some(json!({})),
        )
        .await;
    assert_eq!(
        kept.json()["description"],
        "pier",
        "an absent field is left alone"
    );

    let deleted = app
        .call(Method::DELETE, "/v1/assets/1", Some(&app.admin), None)
        .await;
    assert_eq!(deleted.status, StatusCode::ACCEPTED);
    assert_eq!(deleted.json()["kind"], "purge");
    assert_eq!(app.get("/v1/assets/1").await.code(), "asset_not_found");
    assert_eq!(app.get("/v1/assets").await.json()["total"], 2);
}

#[tokio::test]
async fn bad_json_and_parameters_are_4xx() {
    let app = TestApp::start().await;
    let cases = [
        (
            app.post("/v1/assets", json!({"name": ""})).await,
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
        (
            app.post("/v1/assets", json!({"nom": "x"})).await,
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            app.post("/v1/assets", json!({"name": "x".repeat(201)}))
                .await,
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
        (
            app.get("/v1/assets?limit=0").await,
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
        (
            app.get("/v1/assets?limit=abc").await,
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
        (
            app.get("/v1/assets/abc").await,
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
        (
            app.get("/v1/assets/99").await,
            StatusCode::NOT_FOUND,
            "asset_not_found",
        ),
        (
            app.get("/v1/nothing").await,
            StatusCode::NOT_FOUND,
            "route_not_found",
        ),
        (
            app.get("/v1/tasks?status=done").await,
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
    ];
    for (reply, status, code) in cases {
        assert_eq!(reply.status, status, "{:?}", reply.json());
        assert_eq!(reply.code(), code);
        let err = &reply.json()["error"];
        assert!(err["message"].as_str().is_some_and(|m| !m.is_empty()));
        assert!(err["request_id"].as_str().is_some_and(|m| !m.is_empty()));
    }

    // Not JSON at all, deep nesting, a huge number, the wrong content type.
    let raw = |body: &'static str, ct: &'static str| {
        Request::builder()
            .method(Method::POST)
            .uri("/v1/assets")
            .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
            .header(header::CONTENT_TYPE, ct)
            .body(Body::from(body))
            .unwrap()
    };
    assert_eq!(
        app.send(raw("{not json", "application/json")).await.code(),
        "invalid_json"
    );
    let deep: &'static str =
        Box::leak(format!("{}{}", "[".repeat(5000), "]".repeat(5000)).into_boxed_str());
    assert_eq!(
        app.send(raw(deep, "application/json")).await.status,
        StatusCode::BAD_REQUEST
    );
    let huge: &'static str =
        Box::leak(format!("{{\"name\": 1{}}}", "0".repeat(400)).into_boxed_str());
    assert_eq!(
        app.send(raw(huge, "application/json")).await.status,
        StatusCode::BAD_REQUEST
    );
    let r = app.send(raw("{\"name\": \"x\"}", "text/plain")).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
    );

    // Wrong method: 405 in the same error shape.
    let r = app
        .call(Method::PUT, "/v1/assets", Some(&app.admin), None)
        .await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed")
    );
    // Nothing above stored anything.
    assert_eq!(app.get("/v1/assets").await.json()["total"], 0);
}

#[tokio::test]
async fn surveys_images_and_progress() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let s = app.get(&format!("/v1/surveys/{survey}")).await.json();
    assert_eq!(
        (s["source"].as_str(), s["detection"].as_str()),
        (Some("uav"), Some("model"))
    );
    let bad_date = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": "x", "captured_on": "2026-13-01", "source": "uav"}),
        )
        .await;
    assert_eq!(bad_date.status, StatusCode::BAD_REQUEST);
    let bad_source = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": "x", "captured_on": "2026-01-01", "source": "boat"}),
        )
        .await;
    assert_eq!(bad_source.status, StatusCode::BAD_REQUEST);
    let ext = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": "imported", "captured_on": "2025-04-01", "source": "manual", "detection": "external"}),
        )
        .await;
    assert_eq!(ext.json()["detection"], "external");
    assert_eq!(
        app.get(&format!("/v1/assets/{asset}/surveys")).await.json()["total"],
        2
    );
    assert_eq!(
        app.post(
            "/v1/assets/999/surveys",
            json!({"name": "x", "captured_on": "2026-01-01", "source": "uav"})
        )
        .await
        .code(),
        "asset_not_found"
    );

    let photos: Vec<Vec<u8>> = (0..20).map(|i| jpeg(160, 120, i)).collect();
    let files: Vec<(String, &[u8])> = photos
        .iter()
        .enumerate()
        .map(|(i, p)| (format!("DJI_{i:04}.JPG"), p.as_slice()))
        .collect();
    let refs: Vec<(&str, &[u8])> = files.iter().map(|(n, b)| (n.as_str(), *b)).collect();
    let up = app.upload(survey, &refs).await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    let body = up.json();
    assert_eq!(body["created"], 20);
    assert_eq!(body["files"][3]["file_name"], "DJI_0003.JPG");
    assert_eq!(body["files"][3]["image"]["sha256"], sha256_hex(&photos[3]));

    let progress = app.wait_idle(asset).await;
    assert_eq!(progress["images_total"], 20);
    assert_eq!(progress["ingested"], 20);
    assert_eq!(progress["failed"], 0);
    assert_eq!(progress["chains_up_to_date"], true);

    let list = app
        .get(&format!("/v1/surveys/{survey}/images?limit=5&offset=5"))
        .await
        .json();
    assert_eq!(list["total"], 20);
    assert_eq!(list["items"][0]["file_name"], "DJI_0005.JPG");
    assert!(list["items"][0]["pipeline"]["ingested_at"].is_string());

    let id = body["files"][0]["image_id"].as_i64().unwrap();
    let file = app.get(&format!("/v1/images/{id}/file")).await;
    assert_eq!(file.status, StatusCode::OK);
    assert_eq!(
        file.body, photos[0],
        "the original bytes come back unchanged"
    );
    assert_eq!(file.headers[header::CONTENT_TYPE], "image/jpeg");
    let etag = file.headers[header::ETAG].to_str().unwrap().to_string();
    let again = app
        .send(
            Request::builder()
                .uri(format!("/v1/images/{id}/file"))
                .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
                .header(header::IF_NONE_MATCH, etag)
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(again.status, StatusCode::NOT_MODIFIED);

    let thumb = app.get(&format!("/v1/images/{id}/thumbnail")).await;
    assert_eq!(thumb.status, StatusCode::OK);
    let t = image::load_from_memory(&thumb.body).unwrap();
    assert_eq!(
        (t.width(), t.height()),
        (160, 120),
        "small photos are not enlarged"
    );

    let tasks = app
        .get(&format!(
            "/v1/tasks?asset={asset}&kind=ingest&status=succeeded&limit=100"
        ))
        .await
        .json();
    assert_eq!(tasks["total"], 20);
    let task_id = tasks["items"][0]["task_id"].as_i64().unwrap();
    let task = app.get(&format!("/v1/tasks/{task_id}")).await.json();
    assert_eq!(task["attempts"], 1);
    assert!(task["duration_ms"].is_number());
    let cancel = app
        .call(
            Method::POST,
            &format!("/v1/tasks/{task_id}/cancel"),
            Some(&app.admin),
            None,
        )
        .await;
    assert_eq!(
        (cancel.status, cancel.code().as_str()),
        (StatusCode::CONFLICT, "task_not_cancelable")
    );
    assert_eq!(app.get("/v1/tasks/424242").await.code(), "task_not_found");

    // Deleting an image removes its row and, once the purge task ran, its blob.
    let sha = body["files"][0]["image"]["sha256"]
        .as_str()
        .unwrap()
        .to_string();
    let blob = app
        .dir
        .path()
        .join("blobs/sha256")
        .join(&sha[..2])
        .join(&sha[2..4])
        .join(&sha);
    assert!(blob.exists());
    let del = app
        .call(
            Method::DELETE,
            &format!("/v1/images/{id}"),
            Some(&app.admin),
            None,
        )
        .await;
    assert_eq!(del.status, StatusCode::ACCEPTED);
    app.wait_idle(asset).await;
    assert_eq!(
        app.get(&format!("/v1/images/{id}")).await.code(),
        "image_not_found"
    );
    assert!(
        !blob.exists(),
        "the purge task removes the unreferenced blob"
    );
    assert_eq!(
        app.get(&format!("/v1/assets/{asset}/progress"))
            .await
            .json()["images_total"],
        19
    );

    // Deleting the survey takes its images with it.
    let del = app
        .call(
            Method::DELETE,
            &format!("/v1/surveys/{survey}"),
            Some(&app.admin),
            None,
        )
        .await;
    assert_eq!(del.status, StatusCode::ACCEPTED);
    app.wait_idle(asset).await;
    assert_eq!(
        app.get(&format!("/v1/surveys/{survey}")).await.code(),
        "survey_not_found"
    );
    assert_eq!(
        app.get(&format!("/v1/assets/{asset}/progress"))
            .await
            .json()["images_total"],
        0
    );
    assert_eq!(
        std::fs::read_dir(app.dir.path().join("blobs/sha256"))
            .unwrap()
            .flat_map(|d| std::fs::read_dir(d.unwrap().path()).unwrap())
            .flat_map(|d| std::fs::read_dir(d.unwrap().path()).unwrap())
            .count(),
        0
    );
}

#[tokio::test]
async fn duplicates_are_reported_not_stored_twice() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let photo = jpeg(64, 48, 1);
    let first = app.upload(survey, &[("a.jpg", &photo)]).await;
    assert_eq!(first.status, StatusCode::CREATED);
    let id = first.json()["files"][0]["image_id"].as_i64().unwrap();
    let again = app.upload(survey, &[("renamed.jpg", &photo)]).await;
    assert_eq!(again.status, StatusCode::OK);
    assert_eq!(again.json()["files"][0]["status"], "duplicate");
    assert_eq!(again.json()["files"][0]["image_id"], id);
    // Within one request too.
    let other = jpeg(64, 48, 2);
    let both = app
        .upload(survey, &[("b.jpg", &other), ("b-copy.jpg", &other)])
        .await;
    assert_eq!(both.json()["created"], 1);
    assert_eq!(both.json()["duplicates"], 1);
    assert_eq!(app.wait_idle(asset).await["images_total"], 2);
    // Another asset may hold the same bytes as its own image.
    let (_, survey2) = app.asset_with_survey("Other bridge").await;
    assert_eq!(
        app.upload(survey2, &[("a.jpg", &photo)]).await.status,
        StatusCode::CREATED
    );
}

#[tokio::test]
async fn exif_and_dji_xmp_are_returned() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let photo = jpeg_with_metadata(200, 100, 3, 6);
    let up = app.upload(survey, &[("DJI_0001.JPG", &photo)]).await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    let id = up.json()["files"][0]["image_id"].as_i64().unwrap();
    app.wait_idle(asset).await;
    let image = app.get(&format!("/v1/images/{id}")).await.json();
    let exif = &image["exif"];
    assert_eq!(exif["captured_at"], "2026-05-01T10:11:12");
    assert_eq!(exif["camera_make"], "DJI");
    assert_eq!(exif["camera_model"], "FC6310");
    assert_eq!(exif["orientation"], 6);
    assert!((exif["gps"]["lat"].as_f64().unwrap() - 47.51).abs() < 1e-6);
    assert!((exif["gps"]["lon"].as_f64().unwrap() + 8.25).abs() < 1e-6);
    assert!((exif["gps"]["alt"].as_f64().unwrap() - 421.5).abs() < 1e-6);
    assert_eq!(exif["gimbal"]["yaw"], -12.5);
    assert_eq!(exif["gimbal"]["pitch"], -89.9);
    // Orientation 6: the thumbnail is turned upright (portrait).
    let thumb = image::load_from_memory(&app.get(&format!("/v1/images/{id}/thumbnail")).await.body)
        .unwrap();
    assert_eq!((thumb.width(), thumb.height()), (100, 200));
}

#[tokio::test]
async fn png_and_tiff_are_accepted() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let r = app
        .upload(
            survey,
            &[
                ("a.png", &png(50, 40, 1)),
                ("b.tif", &tiff(30, 20, 2)),
                ("scan", &png(10, 10, 3)),
            ],
        )
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    let files = r.json()["files"].clone();
    assert_eq!(files[0]["image"]["content_type"], "image/png");
    assert_eq!(files[1]["image"]["content_type"], "image/tiff");
    assert_eq!(
        (
            files[1]["image"]["width"].as_i64(),
            files[1]["image"]["height"].as_i64()
        ),
        (Some(30), Some(20))
    );
    assert_eq!(app.wait_idle(asset).await["ingested"], 3);
}

/// Uploaded photos are checked on the pool of the work a client waits on: with every thread
/// of the queue's pool held by background work (a long detection, say), an upload is still
/// answered at once, not after it.
#[tokio::test]
async fn uploads_are_not_queued_behind_background_work() {
    let app = TestApp::start_with(|c| {
        c.queue.cpu_threads = 1;
        c.queue.workers = 0;
    })
    .await;
    let (_, survey) = app.asset_with_survey("Bridge").await;
    let (started, running) = tokio::sync::oneshot::channel();
    let (release, held) = std::sync::mpsc::channel::<()>();
    let cpu = app.service.state.app.cpu.clone();
    let background = tokio::spawn(async move {
        cpu.run(move || {
            let _ = started.send(());
            let _ = held.recv();
        })
        .await
    });
    running
        .await
        .expect("the background job holds the queue's only thread");
    let photo = jpeg(640, 480, 7);
    let answered = tokio::time::timeout(
        std::time::Duration::from_secs(30),
        app.upload(survey, &[("a.jpg", &photo)]),
    )
    .await;
    release.send(()).unwrap();
    background.await.unwrap().unwrap();
    let r = answered.expect("the upload waited for the background job");
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
}

#[tokio::test]
async fn real_inspection_photos_are_ingested() {
    let Some(photos) = shared_photos("uav75/train_img", 20) else {
        eprintln!("skipped: ../shared/data/uav75 is not here");
        return;
    };
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Real bridge").await;
    let refs: Vec<(&str, &[u8])> = photos
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let r = app.upload(survey, &refs).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    let progress = app.wait_idle(asset).await;
    assert_eq!(progress["ingested"].as_i64(), Some(photos.len() as i64));
    assert_eq!(progress["failed"], 0);
}

#[tokio::test]
async fn ops_endpoints() {
    let app = TestApp::start().await;
    let health = app.call(Method::GET, "/healthz", None, None).await;
    assert_eq!(health.status, StatusCode::OK);
    let ready = app.call(Method::GET, "/readyz", None, None).await;
    assert_eq!(
        ready.status,
        StatusCode::OK,
        "run scripts/bootstrap first: {:?}",
        ready.json()
    );
    assert_eq!(ready.json()["database"], "ok");
    assert_eq!(ready.json()["execution_provider"], "cpu");
    assert!(ready.json()["execution_provider_fallback"].is_null());
    assert!(ready.json()["onnxruntime"]
        .as_str()
        .unwrap()
        .contains("ORT"));

    app.get("/v1/assets").await;
    let metrics = app.call(Method::GET, "/metrics", None, None).await;
    let text = String::from_utf8(metrics.body).unwrap();
    assert!(text.contains("trestle_http_requests_total"), "{text}");
    assert!(text.contains("route=\"/v1/assets\""));
    assert!(text.contains("trestle_queue_depth"));

    let spec = app.call(Method::GET, "/openapi.json", None, None).await;
    assert_eq!(spec.status, StatusCode::OK);
    assert!(spec.json()["paths"]["/v1/assets"].is_object());
    let docs = app.call(Method::GET, "/docs/", None, None).await;
    assert_eq!(docs.status, StatusCode::OK);
    assert!(String::from_utf8_lossy(&docs.body).contains("swagger"));
}

#[tokio::test]
async fn readiness_reports_a_missing_runtime() {
    let app =
        TestApp::start_with(|c| c.models.dir = std::path::PathBuf::from("/nonexistent/models"))
            .await;
    let ready = app.call(Method::GET, "/readyz", None, None).await;
    assert_eq!(ready.status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(ready.json()["status"], "not_ready");
    assert!(ready.json()["models"][0]["error"]
        .as_str()
        .unwrap()
        .contains("models.toml"));
}

#[tokio::test]
async fn cancel_an_enqueued_task() {
    // No workers run: the task stays enqueued until canceled.
    let app = TestApp::start_with(|c| c.queue.workers = 0).await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let _ = app.upload(survey, &[("a.jpg", &jpeg(32, 32, 1))]).await;
    let tasks = app.get(&format!("/v1/tasks?asset={asset}")).await.json();
    let id = tasks["items"][0]["task_id"].as_i64().unwrap();
    assert_eq!(tasks["items"][0]["status"], "enqueued");
    let r = app
        .call(
            Method::POST,
            &format!("/v1/tasks/{id}/cancel"),
            Some(&app.admin),
            None,
        )
        .await;
    assert_eq!(r.status, StatusCode::OK);
    assert_eq!(r.json()["status"], "canceled");
}

#[tokio::test]
async fn rate_limit_answers_429_with_retry_after() {
    let app = TestApp::start_with(|c| {
        c.rate_limit.per_second = 0.5;
        c.rate_limit.burst = 3;
    })
    .await;
    for _ in 0..3 {
        assert_eq!(app.get("/v1/assets").await.status, StatusCode::OK);
    }
    let limited = app.get("/v1/assets").await;
    assert_eq!(
        (limited.status, limited.code().as_str()),
        (StatusCode::TOO_MANY_REQUESTS, "rate_limited")
    );
    assert!(
        limited.headers[header::RETRY_AFTER]
            .to_str()
            .unwrap()
            .parse::<u64>()
            .unwrap()
            >= 1
    );
}

#[tokio::test]
async fn keys_lifecycle() {
    let app = TestApp::start().await;
    let created = app
        .post(
            "/v1/keys",
            json!({"name": "tablet", "scopes": ["images.upload", "assets.read"]}),
        )
        .await;
    assert_eq!(created.status, StatusCode::CREATED);
    let key = created.json()["key"].as_str().unwrap().to_string();
    let id = created.json()["id"].as_i64().unwrap();
    let list = app.get("/v1/keys").await.json();
    assert_eq!(list["total"], 2);
    assert!(!list.to_string().contains(&key), "secrets are never listed");
    assert_eq!(
        app.call(Method::GET, "/v1/assets", Some(&key), None)
            .await
            .status,
        StatusCode::OK
    );
    let revoked = app
        .call(
            Method::DELETE,
            &format!("/v1/keys/{id}"),
            Some(&app.admin),
            None,
        )
        .await;
    assert_eq!(revoked.status, StatusCode::NO_CONTENT);
    assert_eq!(
        app.call(Method::GET, "/v1/assets", Some(&key), None)
            .await
            .code(),
        "invalid_api_key"
    );
    assert_eq!(
        app.call(Method::DELETE, "/v1/keys/999", Some(&app.admin), None)
            .await
            .code(),
        "api_key_not_found"
    );
    let bad = app
        .post("/v1/keys", json!({"name": "x", "scopes": ["root"]}))
        .await;
    assert_eq!(bad.status, StatusCode::BAD_REQUEST);
    let past = app
        .post(
            "/v1/keys",
            json!({"name": "x", "scopes": ["*"], "expires_at": "2001-01-01T00:00:00Z"}),
        )
        .await;
    assert_eq!(past.code(), "invalid_parameter");

    // A key cannot grant more than it holds.
    let reader = app.key_with(&["assets.read", "keys.admin"], None).await;
    let escalate = app
        .call(
            Method::POST,
            "/v1/keys",
            Some(&reader),
            Some(json!({"name": "x", "scopes": ["*"]})),
        )
        .await;
    assert_eq!(
        (escalate.status, escalate.code().as_str()),
        (StatusCode::FORBIDDEN, "insufficient_scope")
    );
}

#[tokio::test]
async fn admin_key_file_is_private() {
    use std::os::unix::fs::PermissionsExt;
    let app = TestApp::start().await;
    let path = app.dir.path().join("admin.key");
    assert_eq!(std::fs::read_to_string(&path).unwrap().trim(), app.admin);
    assert_eq!(
        std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
        0o600
    );
}

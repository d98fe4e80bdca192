//! Resumable uploads (tus 1.0: core, creation, checksum, termination) for field tablets: a
//! photo sent in pieces becomes the same image as a multipart upload of it; every refusal is a
//! 4xx that stores nothing; and a real tus client (tuspy, installed by `scripts/bootstrap
//! --test` into .deps/clientgen) resumes an upload whose connection was cut mid-file.

use std::process::Command;

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use base64::Engine;
use serde_json::Value;
use sha2::Digest;

use crate::common::*;

fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn tus(method: Method, uri: &str, key: &str) -> axum::http::request::Builder {
    Request::builder()
        .method(method)
        .uri(uri)
        .header(header::AUTHORIZATION, format!("Bearer {key}"))
        .header("tus-resumable", "1.0.0")
}

async fn create(app: &TestApp, key: &str, survey: i64, length: usize, name: &str) -> Reply {
    app.send(
        tus(Method::POST, &format!("/v1/surveys/{survey}/uploads"), key)
            .header("upload-length", length.to_string())
            .header(
                "upload-metadata",
                format!(
                    "filename {},filetype {}",
                    b64(name.as_bytes()),
                    b64(b"image/jpeg")
                ),
            )
            .body(Body::empty())
            .unwrap(),
    )
    .await
}

async fn patch(
    app: &TestApp,
    key: &str,
    url: &str,
    offset: usize,
    bytes: &[u8],
    checksum: Option<String>,
) -> Reply {
    let mut b = tus(Method::PATCH, url, key)
        .header("upload-offset", offset.to_string())
        .header(header::CONTENT_TYPE, "application/offset+octet-stream");
    if let Some(c) = checksum {
        b = b.header("upload-checksum", c);
    }
    app.send(b.body(Body::from(bytes.to_vec())).unwrap()).await
}

async fn offset(app: &TestApp, key: &str, url: &str) -> Reply {
    app.send(tus(Method::HEAD, url, key).body(Body::empty()).unwrap())
        .await
}

fn sha1_of(bytes: &[u8]) -> String {
    format!("sha1 {}", b64(&sha1::Sha1::digest(bytes)))
}

#[tokio::test]
async fn a_photo_sent_in_pieces_becomes_the_image_a_multipart_upload_of_it_is() {
    let app = TestApp::start_with(|c| c.queue.workers = 0).await;
    let (_, survey) = app.asset_with_survey("Bridge 17").await;
    let key = app.admin.clone();
    let photo = jpeg(640, 480, 3);
    let half = photo.len() / 2;

    let caps = app
        .send(
            Request::builder()
                .method(Method::OPTIONS)
                .uri(format!("/v1/surveys/{survey}/uploads"))
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(caps.status, StatusCode::NO_CONTENT);
    assert_eq!(caps.headers["tus-version"], "1.0.0");
    assert_eq!(
        caps.headers["tus-extension"],
        "creation,checksum,termination"
    );
    assert!(caps.headers["tus-checksum-algorithm"]
        .to_str()
        .unwrap()
        .contains("sha1"));

    let created = create(&app, &key, survey, photo.len(), "IMG_0001.jpg").await;
    assert_eq!(created.status, StatusCode::CREATED, "{:?}", created.json());
    assert_eq!(created.headers["tus-resumable"], "1.0.0");
    assert!(created.headers.contains_key("upload-expires"));
    let url = created.headers[header::LOCATION]
        .to_str()
        .unwrap()
        .to_string();

    let first = patch(
        &app,
        &key,
        &url,
        0,
        &photo[..half],
        Some(sha1_of(&photo[..half])),
    )
    .await;
    assert_eq!(first.status, StatusCode::NO_CONTENT, "{:?}", first.json());
    assert_eq!(first.headers["upload-offset"], half.to_string().as_str());
    let head = offset(&app, &key, &url).await;
    assert_eq!(head.status, StatusCode::OK);
    assert_eq!(head.headers["upload-offset"], half.to_string().as_str());
    assert_eq!(
        head.headers["upload-length"],
        photo.len().to_string().as_str()
    );
    assert_eq!(head.headers[header::CACHE_CONTROL], "no-store");

    // Bytes sent again from the start: refused, the upload unchanged.
    let again = patch(&app, &key, &url, 0, &photo[..half], None).await;
    assert_eq!(
        (again.status, again.code().as_str()),
        (StatusCode::CONFLICT, "upload_offset_mismatch")
    );
    // Bytes damaged on the way: 460, none of them kept.
    let damaged = patch(
        &app,
        &key,
        &url,
        half,
        &photo[half..],
        Some(sha1_of(b"something else")),
    )
    .await;
    assert_eq!(damaged.status.as_u16(), 460);
    assert_eq!(damaged.code(), "checksum_mismatch");
    assert_eq!(
        offset(&app, &key, &url).await.headers["upload-offset"],
        half.to_string().as_str()
    );
    // Nothing is a photo yet.
    assert_eq!(
        app.get(&format!("/v1/surveys/{survey}/images"))
            .await
            .json()["total"],
        0
    );

    let last = patch(
        &app,
        &key,
        &url,
        half,
        &photo[half..],
        Some(format!(
            "sha256 {}",
            b64(&sha2::Sha256::digest(&photo[half..]))
        )),
    )
    .await;
    assert_eq!(last.status, StatusCode::NO_CONTENT, "{:?}", last.json());
    let image: i64 = last.headers["trestle-image-id"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let stored = app.get(&format!("/v1/images/{image}")).await.json();
    assert_eq!(stored["sha256"], hex::encode(sha2::Sha256::digest(&photo)));
    assert_eq!(stored["file_name"], "IMG_0001.jpg");
    assert_eq!(stored["survey_id"], survey);
    let status = app.get(&url).await.json();
    assert_eq!(
        (
            status["offset"].as_u64(),
            status["image_id"].as_i64(),
            status["outcome"].as_str()
        ),
        (Some(photo.len() as u64), Some(image), Some("created"))
    );
    assert_eq!(
        offset(&app, &key, &url).await.headers["trestle-image-id"],
        image.to_string().as_str()
    );
    // Stored as a multipart upload would store it: the same bytes again are that image.
    let multipart = app.upload(survey, &[("IMG_0001.jpg", &photo)]).await.json();
    assert_eq!(multipart["files"][0]["status"], "duplicate");
    assert_eq!(multipart["files"][0]["image_id"], image);
    // Its ingest task is queued like any photo's.
    let tasks = app.get(&format!("/v1/tasks?image={image}")).await.json();
    assert_eq!(tasks["items"][0]["kind"], "ingest");
}

#[tokio::test]
async fn every_refusal_of_a_resumable_upload_is_a_4xx_that_stores_nothing() {
    let app = TestApp::start_with(|c| {
        c.queue.workers = 0;
        c.limits.max_file_bytes = 1 << 20;
    })
    .await;
    let (_, survey) = app.asset_with_survey("Bridge 17").await;
    let key = app.admin.clone();
    let uri = format!("/v1/surveys/{survey}/uploads");
    let no_version = app
        .send(
            Request::builder()
                .method(Method::POST)
                .uri(&uri)
                .header(header::AUTHORIZATION, format!("Bearer {key}"))
                .header("upload-length", "10")
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(
        (no_version.status, no_version.code().as_str()),
        (StatusCode::PRECONDITION_FAILED, "tus_version_unsupported")
    );
    assert_eq!(
        create(&app, &key, survey, 2 << 20, "a.jpg").await.code(),
        "payload_too_large"
    );
    assert_eq!(
        create(&app, &key, survey, 0, "a.jpg").await.code(),
        "empty_file"
    );
    let no_length = app
        .send(tus(Method::POST, &uri, &key).body(Body::empty()).unwrap())
        .await;
    assert_eq!(no_length.code(), "invalid_parameter");
    assert_eq!(
        create(&app, &key, 999, 10, "a.jpg").await.code(),
        "survey_not_found"
    );
    let reader = app.key_with(&["assets.read"], None).await;
    assert_eq!(
        create(&app, &reader, survey, 10, "a.jpg").await.code(),
        "insufficient_scope"
    );

    let url = create(&app, &key, survey, 100, "notes.jpg").await.headers[header::LOCATION]
        .to_str()
        .unwrap()
        .to_string();
    // Only the key that created it sees it.
    let tablet = app.key_with(&["images.upload"], None).await;
    assert_eq!(
        offset(&app, &tablet, &url).await.status,
        StatusCode::NOT_FOUND
    );
    assert_eq!(
        patch(&app, &tablet, &url, 0, b"x", None).await.code(),
        "upload_not_found"
    );
    assert_eq!(
        app.call(Method::GET, &url, Some(&tablet), None)
            .await
            .code(),
        "upload_not_found"
    );
    assert_eq!(
        app.call(Method::GET, &url, None, None).await.code(),
        "missing_api_key"
    );
    assert_eq!(
        offset(&app, &key, "/v1/uploads/0123456789abcdef0123456789abcdef")
            .await
            .status,
        StatusCode::NOT_FOUND
    );
    assert_eq!(
        offset(&app, &key, "/v1/uploads/..%2F..%2Fetc").await.status,
        StatusCode::NOT_FOUND
    );
    let wrong_type = app
        .send(
            tus(Method::PATCH, &url, &key)
                .header("upload-offset", "0")
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from("{}"))
                .unwrap(),
        )
        .await;
    assert_eq!(wrong_type.status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    assert_eq!(
        patch(&app, &key, &url, 0, b"x", Some("md5 AAAA".into()))
            .await
            .code(),
        "unsupported_checksum_algorithm"
    );
    // Past the declared length: refused, nothing kept.
    let past = patch(&app, &key, &url, 0, &[7u8; 150], None).await;
    assert_eq!(past.code(), "payload_too_large");
    assert_eq!(offset(&app, &key, &url).await.headers["upload-offset"], "0");
    // Complete, but not a photo: refused as a multipart upload would be, the upload gone.
    let not_a_photo = patch(&app, &key, &url, 0, &[7u8; 100], None).await;
    assert_eq!(
        (not_a_photo.status, not_a_photo.code().as_str()),
        (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
    );
    assert_eq!(offset(&app, &key, &url).await.status, StatusCode::NOT_FOUND);
    assert_eq!(
        app.get(&format!("/v1/surveys/{survey}/images"))
            .await
            .json()["total"],
        0
    );

    // Termination drops the upload and its bytes.
    let url = create(&app, &key, survey, 100, "b.jpg").await.headers[header::LOCATION]
        .to_str()
        .unwrap()
        .to_string();
    assert_eq!(
        patch(&app, &key, &url, 0, &[1u8; 40], None).await.status,
        StatusCode::NO_CONTENT
    );
    let id = url.rsplit('/').next().unwrap().to_string();
    assert!(app.dir.path().join("uploads").join(&id).exists());
    let gone = app
        .send(tus(Method::DELETE, &url, &key).body(Body::empty()).unwrap())
        .await;
    assert_eq!(gone.status, StatusCode::NO_CONTENT);
    assert_eq!(offset(&app, &key, &url).await.status, StatusCode::NOT_FOUND);
    assert!(!app.dir.path().join("uploads").join(&id).exists());
}

/// A PATCH whose body comes from `rx` chunk by chunk, on its own task: a tablet on a link
/// that may hang. An `Err` ends the body as a dropped connection would.
fn streaming_patch(
    app: &TestApp,
    key: &str,
    url: &str,
    offset: usize,
    length: usize,
    checksum: Option<String>,
) -> (
    tokio::sync::mpsc::UnboundedSender<Result<Vec<u8>, std::io::Error>>,
    tokio::task::JoinHandle<axum::response::Response>,
) {
    use tower::ServiceExt;
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let body = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|chunk| (chunk, rx))
    });
    let mut b = tus(Method::PATCH, url, key)
        .header("upload-offset", offset.to_string())
        .header(header::CONTENT_LENGTH, length.to_string())
        .header(header::CONTENT_TYPE, "application/offset+octet-stream");
    if let Some(c) = checksum {
        b = b.header("upload-checksum", c);
    }
    let request = b.body(Body::from_stream(body)).unwrap();
    let router = app.router.clone();
    (
        tx,
        tokio::spawn(async move { router.oneshot(request).await.unwrap() }),
    )
}

async fn until_offset(app: &TestApp, key: &str, url: &str, want: usize) {
    for _ in 0..200 {
        let len = std::fs::metadata(
            app.dir
                .path()
                .join("uploads")
                .join(url.rsplit('/').next().unwrap()),
        )
        .map(|m| m.len() as usize)
        .unwrap_or(0);
        if len == want {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    panic!(
        "the upload never held {want} bytes: {:?}",
        offset(app, key, url).await.headers
    );
}

#[tokio::test]
async fn a_request_on_a_hung_link_lets_go_of_its_upload_when_the_tablet_comes_back() {
    let app = TestApp::start_with(|c| c.queue.workers = 0).await;
    let (_, survey) = app.asset_with_survey("Bridge 17").await;
    let key = app.admin.clone();
    let photo = jpeg(640, 480, 5);
    let url = create(&app, &key, survey, photo.len(), "IMG_0007.jpg")
        .await
        .headers[header::LOCATION]
        .to_str()
        .unwrap()
        .to_string();

    // The tablet sends 7 000 bytes of the whole photo, then its link hangs: the server still
    // waits on the rest.
    let (old_link, old) = streaming_patch(&app, &key, &url, 0, photo.len(), None);
    old_link.send(Ok(photo[..7000].to_vec())).unwrap();
    until_offset(&app, &key, &url, 7000).await;

    // Back on a new connection it asks where to resume: the hung request lets go of the upload
    // first, keeping what arrived, so the offset told is the one the next PATCH must use.
    let head = offset(&app, &key, &url).await;
    assert_eq!(head.status, StatusCode::OK);
    assert_eq!(head.headers["upload-offset"], "7000");
    let old = tokio::time::timeout(std::time::Duration::from_secs(10), old)
        .await
        .expect("the hung request ended")
        .unwrap();
    assert_eq!(old.status(), StatusCode::CONFLICT);
    // Bytes that still trickle in on the old link are not appended.
    let _ = old_link.send(Ok(photo[7000..9000].to_vec()));
    let rest = patch(&app, &key, &url, 7000, &photo[7000..], None).await;
    assert_eq!(rest.status, StatusCode::NO_CONTENT, "{:?}", rest.json());
    let image: i64 = rest.headers["trestle-image-id"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap();
    let stored = app.get(&format!("/v1/images/{image}/file")).await;
    assert_eq!(stored.status, StatusCode::OK);
    assert_eq!(
        sha2::Sha256::digest(&stored.body),
        sha2::Sha256::digest(&photo)
    );

    // Two PATCHes at one offset never both append: the second takes the upload over, and the
    // first, still streaming, stops.
    let url = create(&app, &key, survey, 30_000, "IMG_0008.jpg")
        .await
        .headers[header::LOCATION]
        .to_str()
        .unwrap()
        .to_string();
    let (first_link, first) = streaming_patch(&app, &key, &url, 0, 30_000, None);
    first_link.send(Ok(vec![1u8; 1000])).unwrap();
    until_offset(&app, &key, &url, 1000).await;
    let (second_link, second) = streaming_patch(&app, &key, &url, 1000, 29_000, None);
    let first = first.await.unwrap();
    assert_eq!(first.status(), StatusCode::CONFLICT);
    let _ = first_link.send(Ok(vec![1u8; 1000]));
    second_link.send(Ok(vec![2u8; 500])).unwrap();
    until_offset(&app, &key, &url, 1500).await;
    drop(second_link);
    assert_eq!(second.await.unwrap().status(), StatusCode::NO_CONTENT);
    assert_eq!(
        offset(&app, &key, &url).await.headers["upload-offset"],
        "1500"
    );

    // A chunk sent with a checksum and cut off part way cannot be checked: none of it is kept.
    let (cut_link, cut) =
        streaming_patch(&app, &key, &url, 1500, 2000, Some(sha1_of(&[3u8; 2000])));
    cut_link.send(Ok(vec![3u8; 800])).unwrap();
    cut_link
        .send(Err(std::io::Error::other("the link dropped")))
        .unwrap();
    assert_eq!(cut.await.unwrap().status(), StatusCode::BAD_REQUEST);
    assert_eq!(
        offset(&app, &key, &url).await.headers["upload-offset"],
        "1500"
    );
}

#[test]
fn a_real_tus_client_resumes_an_upload_cut_off_mid_file() {
    let python = repo().join(".deps/clientgen/bin/python");
    let has_tuspy = python.exists()
        && Command::new(&python)
            .args(["-c", "import tusclient"])
            .status()
            .is_ok_and(|s| s.success());
    if !has_tuspy {
        eprintln!(
            "skipping: tuspy is absent from .deps/clientgen (scripts/bootstrap --test installs it)"
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[("TRESTLE_QUEUE__WORKERS", "1")]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let survey = rt.block_on(server.new_survey());
    let photo = jpeg(1600, 1200, 7);
    assert!(photo.len() > 100_000, "several chunks: {}", photo.len());
    let path = dir.path().join("IMG_0042.jpg");
    std::fs::write(&path, &photo).unwrap();
    let run = Command::new(&python)
        .arg(repo().join("tests/clients/tus_resume.py"))
        .arg(&server.base)
        .arg(&server.key)
        .arg(survey.to_string())
        .arg(&path)
        .output()
        .expect("run tuspy");
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "tuspy failed:\n{stdout}\n{}\n{}",
        String::from_utf8_lossy(&run.stderr),
        server.log_tail()
    );
    let out: Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(out["after_chunks"], 3 * 16 * 1024, "{out}");
    // The bytes that arrived before the cut were kept: the client resumed past them.
    let resumed = out["resumed_at"].as_u64().unwrap();
    assert!(
        resumed > 3 * 16 * 1024 && resumed <= 3 * 16 * 1024 + 7000,
        "{out}\n{}",
        server.log_tail()
    );
    assert_eq!(out["final"], photo.len(), "{out}");
    let path = out["url"]
        .as_str()
        .unwrap()
        .trim_start_matches(&server.base)
        .to_string();
    let status = rt.block_on(server.get_json(&path));
    let image = status["image_id"]
        .as_i64()
        .unwrap_or_else(|| panic!("{status}"));
    let stored = rt.block_on(server.get_json(&format!("/v1/images/{image}")));
    assert_eq!(
        stored["sha256"],
        hex::encode(sha2::Sha256::digest(&photo)),
        "the same bytes"
    );
    assert_eq!(stored["file_name"], "IMG_0042.jpg");
}

//! Bad uploads each get their documented 4xx, store nothing, and the server keeps serving.

use crate::common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

use axum::http::StatusCode;
use common::*;

struct Case {
    name: &'static str,
    file_name: &'static str,
    bytes: Vec<u8>,
    status: StatusCode,
    code: &'static str,
}

fn cases() -> Vec<Case> {
    let good = jpeg(200, 150, 9);
    let mut corrupt_png = png(64, 64, 1);
    let mid = corrupt_png.len() / 2;
    corrupt_png[mid..mid + 16].copy_from_slice(&[0xAB; 16]);
    vec![
        Case {
            name: "truncated JPEG",
            file_name: "cut.jpg",
            bytes: good[..good.len() / 2].to_vec(),
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "undecodable_image",
        },
        Case {
            name: "JPEG header only",
            file_name: "head.jpg",
            bytes: good[..20].to_vec(),
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "undecodable_image",
        },
        Case {
            name: "zero bytes",
            file_name: "empty.jpg",
            bytes: vec![],
            status: StatusCode::BAD_REQUEST,
            code: "empty_file",
        },
        Case {
            name: "PNG named .jpg",
            file_name: "photo.jpg",
            bytes: png(32, 32, 2),
            status: StatusCode::UNSUPPORTED_MEDIA_TYPE,
            code: "media_type_mismatch",
        },
        Case {
            name: "text file",
            file_name: "notes.txt",
            bytes: b"crack at pier 3, 2 mm wide\n".to_vec(),
            status: StatusCode::UNSUPPORTED_MEDIA_TYPE,
            code: "unsupported_media_type",
        },
        Case {
            name: "60000x60000 header",
            file_name: "bomb.png",
            bytes: png_bomb(60_000, 60_000),
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "image_too_large",
        },
        Case {
            name: "corrupt PNG data",
            file_name: "bad.png",
            bytes: corrupt_png,
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "undecodable_image",
        },
        Case {
            name: "truncated TIFF",
            file_name: "cut.tif",
            bytes: tiff(64, 64, 3)[..100].to_vec(),
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code: "undecodable_image",
        },
    ]
}

#[tokio::test]
async fn each_bad_file_gets_its_4xx_and_nothing_is_stored() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    for case in cases() {
        let r = app.upload(survey, &[(case.file_name, &case.bytes)]).await;
        assert_eq!(
            (r.status, r.code().as_str()),
            (case.status, case.code),
            "{}: {:?}",
            case.name,
            r.json()
        );
        // A bad file refuses the whole request, good files beside it included.
        let good = jpeg(40, 30, 77);
        let mixed = app
            .upload(
                survey,
                &[("good.jpg", &good), (case.file_name, &case.bytes)],
            )
            .await;
        assert_eq!(
            mixed.status, case.status,
            "{} beside a good file",
            case.name
        );
        assert!(mixed.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains("file 2"));
    }
    let progress = app.wait_idle(asset).await;
    assert_eq!(
        progress["images_total"], 0,
        "no bad request stored an image"
    );
    let temp_left = std::fs::read_dir(app.dir.path().join("blobs/tmp"))
        .unwrap()
        .count();
    assert_eq!(temp_left, 0, "temp files are removed");
    let blobs = std::fs::read_dir(app.dir.path().join("blobs/sha256"))
        .unwrap()
        .count();
    assert_eq!(blobs, 0, "no blob was persisted");
}

#[tokio::test]
async fn form_limits() {
    let app = TestApp::start_with(|c| {
        c.limits.max_files_per_request = 3;
        c.limits.max_file_bytes = 10_000;
    })
    .await;
    let (_, survey) = app.asset_with_survey("Bridge").await;
    let small: Vec<Vec<u8>> = (0..4).map(|i| jpeg(16, 16, i)).collect();
    let refs: Vec<(&str, &[u8])> = small.iter().map(|b| ("x.jpg", b.as_slice())).collect();
    let r = app.upload(survey, &refs).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::PAYLOAD_TOO_LARGE, "too_many_files")
    );
    let big = jpeg(400, 400, 5);
    assert!(big.len() > 10_000);
    let r = app.upload(survey, &[("big.jpg", &big)]).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large")
    );
    let r = app.upload(survey, &[]).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::BAD_REQUEST, "missing_file")
    );
    // Not multipart at all.
    let r = app
        .post(
            &format!("/v1/surveys/{survey}/images"),
            serde_json::json!({"file": "x"}),
        )
        .await;
    assert_eq!(r.status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    // Directories are stripped from file names; very long names are cut to 255 bytes.
    let r = app
        .upload(survey, &[("../../etc/passwd.jpg", &small[0])])
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    assert_eq!(r.json()["files"][0]["file_name"], "passwd.jpg");
    let long = format!("{}.jpg", "é".repeat(300));
    let r = app.upload(survey, &[(long.as_str(), &small[1])]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    assert!(r.json()["files"][0]["file_name"].as_str().unwrap().len() <= 255);
}

/// Sends raw HTTP and returns the status line and the rest.
fn raw_http(addr: &str, request: &[u8]) -> (String, String) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    stream.write_all(request).unwrap();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                out.extend_from_slice(&buf[..n]);
                if String::from_utf8_lossy(&out).contains("}}") {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    let text = String::from_utf8_lossy(&out).into_owned();
    let status = text.lines().next().unwrap_or_default().to_string();
    (status, text)
}

#[test]
fn a_real_server_refuses_hostile_requests_and_keeps_serving() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let addr = server.base.trim_start_matches("http://").to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let key = server.key.clone();
    let survey = rt.block_on(server.new_survey());

    // A 5 GB Content-Length is refused before a byte of the body is sent.
    let (status, text) = raw_http(
        &addr,
        format!(
            "POST /v1/surveys/{survey}/images HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: 5000000000\r\n\r\n"
        )
        .as_bytes(),
    );
    assert!(status.contains("413"), "{text}");
    assert!(text.contains("payload_too_large"), "{text}");

    // Each bad file over real HTTP.
    for case in cases() {
        let response = rt
            .block_on(server.upload(survey, &[(case.file_name, &case.bytes)]))
            .unwrap();
        assert_eq!(
            response.status().as_u16(),
            case.status.as_u16(),
            "{}",
            case.name
        );
    }
    // A body cut off mid-part.
    let (boundary, body) = multipart(&[("a.jpg", &jpeg(100, 100, 1))]);
    let cut = &body[..body.len() / 2];
    let mut request = format!(
        "POST /v1/surveys/{survey}/images HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        cut.len()
    )
    .into_bytes();
    request.extend_from_slice(cut);
    let (status, text) = raw_http(&addr, &request);
    assert!(status.contains("400"), "{text}");

    // Still serving, and nothing was stored.
    rt.block_on(async {
        let health = client().get(server.url("/healthz")).send().await.unwrap();
        assert_eq!(health.status().as_u16(), 200);
        let list = server
            .get_json(&format!("/v1/surveys/{survey}/images"))
            .await;
        assert_eq!(list["total"], 0);
    });
}

/// Body limits come from the configuration (`limits`): a detection import may be larger than
/// any other JSON body (`max_import_bytes`); a body that declares no length, as these
/// in-process requests do, is cut at its limit; and one that declares too much is refused
/// before it is read. Each refusal is 413 `payload_too_large` with nothing stored.
#[tokio::test]
async fn a_detection_import_has_its_own_body_limit_and_every_body_is_cut_at_its_limit() {
    let app = TestApp::start_with(|c| c.limits.max_import_bytes = 3 << 20).await;
    let asset = app.new_asset("limits").await;
    let survey = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            serde_json::json!({"name": "s", "captured_on": "2024-05-01", "source": "uav", "detection": "external"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let up = app.upload(survey, &[("a.jpg", &jpeg(200, 150, 3))]).await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    // An import padded past 2 MiB by a field COCO readers ignore.
    let import = |pad: usize| {
        serde_json::json!({
            "images": [{"id": 1, "file_name": "a.jpg", "width": 200, "height": 150}],
            "categories": [{"id": 1, "name": "crack"}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 20],
                             "segmentation": [[10, 10, 30, 10, 30, 30, 10, 30]]}],
            "info": {"description": "x".repeat(pad)}
        })
    };
    let too_big = app
        .post(&format!("/v1/surveys/{survey}/detections"), import(7 << 19))
        .await;
    assert_eq!(too_big.status, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(too_big.code(), "payload_too_large");
    assert_eq!(
        stored_detections(&app, survey).await,
        0,
        "a refused import stored nothing"
    );
    let fits = app
        .post(&format!("/v1/surveys/{survey}/detections"), import(5 << 19))
        .await;
    assert_eq!(fits.status, StatusCode::ACCEPTED, "{:?}", fits.json());
    assert_eq!(stored_detections(&app, survey).await, 1);

    // Any other JSON body: 2 MiB, whether it says its length or not.
    let assets_before = app.get("/v1/assets").await.json()["total"]
        .as_i64()
        .unwrap();
    let long = serde_json::json!({"name": "long", "description": "x".repeat(5 << 19)});
    let cut = app.post("/v1/assets", long.clone()).await;
    assert_eq!(cut.status, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(cut.code(), "payload_too_large");
    let declared = app
        .send(
            axum::http::Request::post("/v1/assets")
                .header("authorization", format!("Bearer {}", app.admin))
                .header("content-type", "application/json")
                .header("content-length", (3u64 << 20).to_string())
                .body(axum::body::Body::from("{}"))
                .unwrap(),
        )
        .await;
    assert_eq!(declared.status, StatusCode::PAYLOAD_TOO_LARGE);
    let assets_after = app.get("/v1/assets").await.json()["total"]
        .as_i64()
        .unwrap();
    assert_eq!(assets_after, assets_before, "no asset was created");
}

/// How many detections the survey's first photo has.
async fn stored_detections(app: &TestApp, survey: i64) -> usize {
    let images = app
        .get(&format!("/v1/surveys/{survey}/images"))
        .await
        .json();
    let id = images["items"][0]["id"].as_i64().unwrap();
    app.get(&format!("/v1/images/{id}/detections")).await.json()["items"]
        .as_array()
        .map_or(0, Vec::len)
}

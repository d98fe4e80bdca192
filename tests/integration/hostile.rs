//! A hostile corpus, each input with the answer it must get: JSON bombs, absurd numbers, COCO
//! imports whose masks do not fit their photos, EXIF with absurd values, multipart with
//! thousands of parts, NUL bytes in names, a full disk, a slow trickle. Nothing is stored
//! half-way and the service keeps serving. (Bad image files are in bad_input.rs.)

use crate::common;

use std::io::Write;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use common::*;
use serde_json::{json, Value};

/// A JPEG whose EXIF holds absurd values: latitude 500°, a zero-denominator longitude,
/// orientation 99, a 13th month and an altitude of 10^9 m.
fn jpeg_with_absurd_exif() -> Vec<u8> {
    use exif::{Field, In, Rational, Tag, Value as V};
    let ascii = |s: &str| V::Ascii(vec![s.as_bytes().to_vec()]);
    let fields = [
        (Tag::Orientation, V::Short(vec![99])),
        (Tag::DateTimeOriginal, ascii("2026:13:45 99:99:99")),
        (Tag::GPSLatitudeRef, ascii("N")),
        (
            Tag::GPSLatitude,
            V::Rational(vec![
                Rational::from((500, 1)),
                Rational::from((0, 1)),
                Rational::from((0, 1)),
            ]),
        ),
        (Tag::GPSLongitudeRef, ascii("Q")),
        (
            Tag::GPSLongitude,
            V::Rational(vec![
                Rational::from((8, 0)),
                Rational::from((0, 0)),
                Rational::from((0, 0)),
            ]),
        ),
        (
            Tag::GPSAltitude,
            V::Rational(vec![Rational::from((1_000_000_000, 1))]),
        ),
    ];
    let mut writer = exif::experimental::Writer::new();
    let owned: Vec<Field> = fields
        .into_iter()
        .map(|(tag, value)| Field {
            tag,
            ifd_num: In::PRIMARY,
            value,
        })
        .collect();
    for f in &owned {
        writer.push_field(f);
    }
    let mut tiff = std::io::Cursor::new(Vec::new());
    writer.write(&mut tiff, false).unwrap();
    trestle_lab::simulate::render::insert_exif(&jpeg(120, 90, 5), &tiff.into_inner())
}

async fn raw_json(app: &TestApp, method: Method, uri: &str, body: String) -> Reply {
    app.send(
        Request::builder()
            .method(method)
            .uri(uri)
            .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body))
            .unwrap(),
    )
    .await
}

async fn counts(app: &TestApp) -> (i64, i64, i64) {
    let pool = app.service.state.app.db.sqlite();
    let q = |sql: &'static str| async move {
        sqlx::query_scalar::<_, i64>(sql)
            .fetch_one(pool)
            .await
            .unwrap()
    };
    (
        q("SELECT COUNT(*) FROM assets").await,
        q("SELECT COUNT(*) FROM images").await,
        q("SELECT COUNT(*) FROM detections").await,
    )
}

#[tokio::test]
async fn hostile_json_and_imports_get_their_4xx_and_store_nothing() {
    let app = TestApp::start().await;
    let (asset, _) = app.asset_with_survey("Bridge").await;
    let external = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": "imported", "captured_on": "2026-05-01", "source": "uav", "detection": "external"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let photo = jpeg(200, 150, 3);
    let up = app.upload(external, &[("p.jpg", &photo)]).await;
    assert_eq!(up.status, StatusCode::CREATED);
    app.wait_idle(asset).await;
    let before = counts(&app).await;

    let import = |segmentation: Value, width: Value| {
        json!({
            "images": [{"id": 1, "file_name": "p.jpg", "width": width, "height": 150}],
            "categories": [{"id": 1, "name": "crack"}],
            "annotations": [{"id": 5, "image_id": 1, "category_id": 1, "segmentation": segmentation}]
        })
        .to_string()
    };
    let detections = format!("/v1/surveys/{external}/detections");
    let cases: Vec<(&str, Method, String, String, StatusCode, &str)> = vec![
        (
            "JSON nested 100 000 deep",
            Method::POST,
            "/v1/assets".into(),
            format!("{}{}", "[".repeat(100_000), "]".repeat(100_000)),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "an object nested 10 000 deep in a field",
            Method::POST,
            "/v1/assets".into(),
            format!(
                "{{\"name\": {}1{}}}",
                "{\"a\":".repeat(10_000),
                "}".repeat(10_000)
            ),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "a number of 400 digits for an id",
            Method::POST,
            "/v1/keys".into(),
            format!(
                "{{\"name\": \"k\", \"scopes\": [\"assets.read\"], \"asset_ids\": [{}]}}",
                "9".repeat(400)
            ),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "1e999 as a photo width",
            Method::POST,
            detections.clone(),
            import(json!([[10, 10, 50, 10, 50, 50]]), json!(1))
                .replace("\"width\":1", "\"width\":1e999"),
            StatusCode::BAD_REQUEST,
            "invalid_json",
        ),
        (
            "a polygon far outside its photo",
            Method::POST,
            detections.clone(),
            import(json!([[-1e9, -1e9, 5e9, -1e9, 5e9, 5e9]]), json!(200)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_mask",
        ),
        (
            "a polygon with NaN-like huge values",
            Method::POST,
            detections.clone(),
            import(
                json!([[1e308, 1e308, -1e308, 1e308, 0, -1e308]]),
                json!(200),
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_mask",
        ),
        (
            "an RLE of another size than the photo",
            Method::POST,
            detections.clone(),
            import(json!({"size": [10, 10], "counts": "0d1"}), json!(200)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_mask",
        ),
        (
            "an RLE whose counts overrun its size",
            Method::POST,
            detections.clone(),
            import(
                json!({"size": [150, 200], "counts": "0000000000000000000000zzzzzzzzzz"}),
                json!(200),
            ),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_mask",
        ),
        (
            "a photo size that contradicts the upload",
            Method::POST,
            detections.clone(),
            import(json!([[10, 10, 50, 10, 50, 50]]), json!(4_000_000_000u64)),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_mask",
        ),
        (
            "a limit of 10^20 in a query",
            Method::GET,
            format!("/v1/assets/{asset}/chains?limit=100000000000000000000"),
            String::new(),
            StatusCode::BAD_REQUEST,
            "invalid_parameter",
        ),
    ];
    let mut tried = 0;
    for (name, method, uri, body, status, code) in cases {
        let r = if method == Method::GET {
            app.get(&uri).await
        } else {
            raw_json(&app, method, &uri, body).await
        };
        assert_eq!(
            (r.status, r.code().as_str()),
            (status, code),
            "{name}: {:?}",
            r.json()
        );
        tried += 1;
    }
    app.wait_idle(asset).await;
    assert_eq!(
        counts(&app).await,
        before,
        "a refused request stored something"
    );
    eprintln!("{tried} hostile JSON requests refused");
}

#[tokio::test]
async fn absurd_exif_is_ignored_not_fatal() {
    let app = TestApp::start().await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let r = app
        .upload(survey, &[("absurd.jpg", &jpeg_with_absurd_exif())])
        .await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    let id = r.json()["files"][0]["image_id"].as_i64().unwrap();
    app.wait_idle(asset).await;
    let image = app.get(&format!("/v1/images/{id}")).await.json();
    assert!(image["pipeline"]["indexed_at"].is_string(), "{image}");
    assert!(image["pipeline"]["failed_at"].is_null(), "{image}");
    for field in ["captured_at", "gps", "orientation"] {
        assert!(
            image["exif"][field].is_null(),
            "{field} kept an absurd value: {image}"
        );
    }
    assert_eq!(
        (image["width"].as_i64(), image["height"].as_i64()),
        (Some(120), Some(90))
    );
}

#[tokio::test]
async fn multipart_floods_and_control_characters_are_refused() {
    let app = TestApp::start().await;
    let (_, survey) = app.asset_with_survey("Bridge").await;
    let tiny = jpeg(16, 16, 1);
    // Thousands of file parts: refused at the per-request limit, nothing stored.
    let many: Vec<(&str, &[u8])> = (0..5000).map(|_| ("x.jpg", tiny.as_slice())).collect();
    let r = app.upload(survey, &many).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::PAYLOAD_TOO_LARGE, "too_many_files")
    );
    // Thousands of empty non-file parts: refused at the first one.
    let boundary = "flood";
    let mut body = Vec::new();
    for i in 0..5000 {
        body.extend_from_slice(
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"f{i}\"\r\n\r\n\r\n")
                .as_bytes(),
        );
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    let r = app
        .send(
            Request::builder()
                .method(Method::POST)
                .uri(format!("/v1/surveys/{survey}/images"))
                .header(header::AUTHORIZATION, format!("Bearer {}", app.admin))
                .header(
                    header::CONTENT_TYPE,
                    format!("multipart/form-data; boundary={boundary}"),
                )
                .body(Body::from(body))
                .unwrap(),
        )
        .await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::BAD_REQUEST, "invalid_multipart")
    );
    // NUL bytes and other control characters in a part's header make a malformed body.
    for name in ["pier\0 3.jpg", "pier\u{7} 3\u{1b}.jpg"] {
        let r = app.upload(survey, &[(name, &tiny)]).await;
        assert_eq!(
            (r.status, r.code().as_str()),
            (StatusCode::BAD_REQUEST, "invalid_multipart"),
            "{name:?}"
        );
    }
    let list = app
        .get(&format!("/v1/surveys/{survey}/images"))
        .await
        .json();
    assert_eq!(list["total"], 0, "nothing of them was stored");
}

#[tokio::test]
async fn a_disk_without_room_refuses_uploads_before_storing_a_byte() {
    let app = TestApp::start_with(|c| c.limits.min_free_disk_bytes = u64::MAX / 4).await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let r = app.upload(survey, &[("p.jpg", &jpeg(64, 48, 1))]).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::INSUFFICIENT_STORAGE, "insufficient_storage"),
        "{:?}",
        r.json()
    );
    assert!(r.headers.contains_key(header::RETRY_AFTER));
    assert_eq!(app.wait_idle(asset).await["images_total"], 0);
    assert_eq!(
        std::fs::read_dir(app.dir.path().join("blobs/tmp"))
            .unwrap()
            .count(),
        0
    );
}

/// A real full file system (a 4 MiB tmpfs), where the kernel says ENOSPC mid-write.
#[tokio::test]
async fn a_full_file_system_answers_507_and_keeps_the_database_sound() {
    let mount = tempfile::tempdir().unwrap();
    let ok = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs"])
        .arg(mount.path())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!(
            "skipping: cannot mount a tmpfs here (needs root outside a locked-down container)"
        );
        return;
    }
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            // Lazily: the service's last handles close as the test's runtime winds down.
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&self.0)
                .status();
        }
    }
    let _guard = Unmount(mount.path().to_path_buf());
    let data = mount.path().join("data");
    let app = TestApp::start_with(|c| {
        c.data_dir = data.clone();
        c.limits.min_free_disk_bytes = 0;
    })
    .await;
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let small = jpeg(64, 48, 2);
    let r = app.upload(survey, &[("small.jpg", &small)]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    // Noise does not compress: ~6 MB of JPEG cannot fit in what is left of 4 MiB.
    let big = {
        let img = image::RgbImage::from_fn(1800, 1400, |x, y| {
            let h = (x.wrapping_mul(2_654_435_761) ^ y.wrapping_mul(40_503))
                .wrapping_mul(2_246_822_519);
            image::Rgb([(h >> 8) as u8, (h >> 16) as u8, (h >> 24) as u8])
        });
        let mut out = std::io::Cursor::new(Vec::new());
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 100)
            .encode_image(&img)
            .unwrap();
        out.into_inner()
    };
    assert!(big.len() > 4 << 20, "{} bytes", big.len());
    let r = app.upload(survey, &[("big.jpg", &big)]).await;
    assert_eq!(
        (r.status, r.code().as_str()),
        (StatusCode::INSUFFICIENT_STORAGE, "insufficient_storage"),
        "{:?}",
        r.json()
    );
    let progress = app.wait_idle(asset).await;
    assert_eq!(
        progress["images_total"], 1,
        "the first photo is kept, the second not"
    );
    let db = &app.service.state.app.db;
    assert_eq!(db.integrity_check().await.unwrap(), "ok");
    let left: Vec<_> = std::fs::read_dir(data.join("blobs/tmp"))
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(left.is_empty(), "temp files left behind: {left:?}");
    let stored = app
        .get(&format!("/v1/surveys/{survey}/images"))
        .await
        .json();
    assert_eq!(stored["items"][0]["file_name"], "small.jpg");
}

#[test]
fn a_slow_trickle_upload_is_cut_at_the_upload_deadline() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[("TRESTLE_LIMITS__UPLOAD_TIMEOUT_SECS", "2")]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let survey = rt.block_on(server.new_survey());
    let addr = server.base.trim_start_matches("http://").to_string();
    let (boundary, body) = multipart(&[("slow.jpg", &jpeg(200, 150, 4))]);
    let mut stream = TcpStream::connect(&addr).unwrap();
    stream
        .write_all(
            format!(
                "POST /v1/surveys/{survey}/images HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\nContent-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {}\r\n\r\n",
                server.key,
                body.len()
            )
            .as_bytes(),
        )
        .unwrap();
    // A byte every 100 ms: the whole body would take minutes.
    stream
        .set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let started = Instant::now();
    let mut answer = Vec::new();
    for byte in &body {
        if stream.write_all(std::slice::from_ref(byte)).is_err() {
            break;
        }
        let mut buf = [0u8; 4096];
        if let Ok(n) = std::io::Read::read(&mut stream, &mut buf) {
            answer.extend_from_slice(&buf[..n]);
            if n == 0 || String::from_utf8_lossy(&answer).contains("}}") {
                break;
            }
        }
        assert!(started.elapsed() < Duration::from_secs(20), "never cut off");
    }
    let text = String::from_utf8_lossy(&answer);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("request_timeout"), "{text}");
    let elapsed = started.elapsed();
    assert!(
        elapsed >= Duration::from_secs(2) && elapsed < Duration::from_secs(10),
        "{elapsed:?}"
    );
    rt.block_on(async {
        let list = server
            .get_json(&format!("/v1/surveys/{survey}/images"))
            .await;
        assert_eq!(list["total"], 0, "nothing of the trickle was stored");
    });
}

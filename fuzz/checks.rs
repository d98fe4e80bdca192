//! What each fuzz target checks, shared by the cargo fuzz targets (fuzz_targets/) and by the
//! corpus replay in `make test` (tests/integration/fuzz_corpus.rs). Each function takes arbitrary bytes and
//! panics only when the service would misbehave on them.

#![allow(dead_code)] // each target uses one check of the four

use std::sync::OnceLock;

use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use http_body_util::BodyExt;
use tower::ServiceExt;
use trestle_core::coco::{rle_of_crop, Mask};

/// The multipart boundary the upload target's inputs use.
pub const BOUNDARY: &str = "trestlefuzz";
/// The photo of the import target's survey.
pub const PHOTO: &str = "a.jpg";
pub const PHOTO_SIZE: (u32, u32) = (64, 48);

/// COCO compressed RLE: the first two bytes give the mask's height and width (below 64), the
/// rest is the counts string. A string that decodes must re-encode canonically, and the crop
/// encoder must agree with the full-mask one.
pub fn coco_rle(data: &[u8]) {
    let [h, w, counts @ ..] = data else {
        return;
    };
    let (h, w) = (u32::from(h % 64), u32::from(w % 64));
    let counts = String::from_utf8_lossy(counts);
    let Ok(mask) = Mask::from_rle([h, w], &counts) else {
        return;
    };
    assert!(mask.area() <= u64::from(w) * u64::from(h));
    let ours = mask.to_rle();
    let back = Mask::from_rle([h, w], &ours).expect("our own RLE decodes");
    assert_eq!(back, mask, "RLE round trip");
    assert_eq!(back.to_rle(), ours, "our RLE is canonical");
    if let Some([x0, y0, bw, bh]) = mask.bbox() {
        assert!(x0 + bw <= w && y0 + bh <= h, "bbox inside the mask");
        let crop: Vec<u8> = (y0..y0 + bh)
            .flat_map(|y| (x0..x0 + bw).map(move |x| (x, y)))
            .map(|(x, y)| u8::from(mask.get(x, y)))
            .collect();
        assert_eq!(
            rle_of_crop(w, h, [x0, y0, bw, bh], &crop),
            ours,
            "crop RLE = full-mask RLE"
        );
    } else {
        assert_eq!(mask.area(), 0);
    }
}

/// EXIF and DJI XMP from arbitrary bytes: never a panic, and whatever is read is in range.
pub fn exif(data: &[u8]) {
    let e = trestle_vision::exif::from_bytes(data);
    if let Some(o) = e.orientation {
        assert!((1..=8).contains(&o), "orientation {o}");
    }
    if let Some(g) = e.gps {
        assert!((-90.0..=90.0).contains(&g.lat) && (-180.0..=180.0).contains(&g.lon));
        assert!(g.alt.is_none_or(f64::is_finite));
    }
    for text in [&e.camera_make, &e.camera_model].into_iter().flatten() {
        assert!(text.chars().count() <= 128 && !text.chars().any(char::is_control));
    }
    if let Some(t) = &e.captured_at {
        assert!(t.len() == 19 || t.len() == 25, "capture time {t:?}");
    }
    if let Some(g) = e.gimbal {
        assert!(g.yaw.is_finite() && g.pitch.is_finite() && g.roll.is_finite());
    }
}

/// An in-process service with no workers: an asset with a `detection: model` survey (uploads)
/// and an external survey holding one photo (imports).
pub struct Http {
    rt: tokio::runtime::Runtime,
    router: axum::Router,
    key: String,
    data_dir: std::path::PathBuf,
    upload_survey: i64,
    import_survey: i64,
}

impl Http {
    pub fn get() -> &'static Http {
        static HTTP: OnceLock<Http> = OnceLock::new();
        HTTP.get_or_init(Http::start)
    }

    fn start() -> Http {
        let dir = Box::leak(Box::new(tempfile::tempdir().unwrap()));
        let mut config = trestle::config::Config {
            data_dir: dir.path().join("data"),
            ..Default::default()
        };
        // No models (nothing runs them: no workers), no rate limit, no free-disk floor.
        config.models.dir = dir.path().join("no-models");
        config.queue.workers = 0;
        config.rate_limit.per_second = 0.0;
        config.limits.min_free_disk_bytes = 0;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let service = rt.block_on(trestle::Service::start(config)).unwrap();
        let key = service.new_admin_key.clone().unwrap();
        let router = service.router();
        // Its workers and sweeper live as long as the process.
        let service = Box::leak(Box::new(service));
        let mut http = Http {
            rt,
            router,
            key,
            data_dir: service.state.app.config.data_dir.clone(),
            upload_survey: 0,
            import_survey: 0,
        };
        let asset = http.json("/v1/assets", r#"{"name": "fuzz"}"#)["id"]
            .as_i64()
            .unwrap();
        http.upload_survey = http.json(
            &format!("/v1/assets/{asset}/surveys"),
            r#"{"name": "model", "captured_on": "2026-01-01", "source": "uav"}"#,
        )["id"]
            .as_i64()
            .unwrap();
        http.import_survey = http.json(
            &format!("/v1/assets/{asset}/surveys"),
            r#"{"name": "external", "captured_on": "2026-01-01", "source": "uav", "detection": "external"}"#,
        )["id"]
            .as_i64()
            .unwrap();
        let (status, body) = http.send(
            &format!("/v1/surveys/{}/images", http.import_survey),
            &format!("multipart/form-data; boundary={BOUNDARY}"),
            multipart(&[(PHOTO, &tiny_jpeg())]),
        );
        assert_eq!(status, StatusCode::CREATED, "{body}");
        http
    }

    fn send(&self, uri: &str, content_type: &str, body: Vec<u8>) -> (StatusCode, String) {
        let request = Request::post(uri)
            .header(header::AUTHORIZATION, format!("Bearer {}", self.key))
            .header(header::CONTENT_TYPE, content_type)
            .body(Body::from(body))
            .unwrap();
        self.rt.block_on(async {
            let response = self.router.clone().oneshot(request).await.unwrap();
            let status = response.status();
            let bytes = response.into_body().collect().await.unwrap().to_bytes();
            (status, String::from_utf8_lossy(&bytes).into_owned())
        })
    }

    fn json(&self, uri: &str, body: &str) -> serde_json::Value {
        let (status, text) = self.send(uri, "application/json", body.as_bytes().to_vec());
        assert!(status.is_success(), "{uri}: {status} {text}");
        serde_json::from_str(&text).unwrap()
    }

    fn count(&self, survey: i64) -> i64 {
        let request = Request::get(format!("/v1/surveys/{survey}/images?limit=1"))
            .header(header::AUTHORIZATION, format!("Bearer {}", self.key))
            .body(Body::empty())
            .unwrap();
        self.rt.block_on(async {
            let response = self.router.clone().oneshot(request).await.unwrap();
            let bytes = response.into_body().collect().await.unwrap().to_bytes();
            serde_json::from_slice::<serde_json::Value>(&bytes).unwrap()["total"]
                .as_i64()
                .unwrap()
        })
    }

    fn temp_files(&self) -> usize {
        std::fs::read_dir(self.data_dir.join("blobs/tmp"))
            .map(|d| d.count())
            .unwrap_or(0)
    }
}

/// A refusal is a 4xx with the error shape; nothing else is a 5xx.
fn check_answer(what: &str, status: StatusCode, body: &str) {
    assert!(!status.is_server_error(), "{what}: {status} {body}");
    if status.is_client_error() {
        let v: serde_json::Value = serde_json::from_str(body).unwrap_or_else(|e| {
            panic!("{what}: {status} with a body that is not JSON ({e}): {body}")
        });
        assert!(v["error"]["code"].is_string(), "{what}: {status} {body}");
    }
}

/// Arbitrary bytes as a multipart upload: refused with a 4xx and nothing stored, or stored.
pub fn upload(data: &[u8]) {
    let http = Http::get();
    let before = http.count(http.upload_survey);
    let (status, body) = http.send(
        &format!("/v1/surveys/{}/images", http.upload_survey),
        &format!("multipart/form-data; boundary={BOUNDARY}"),
        data.to_vec(),
    );
    check_answer("upload", status, &body);
    let after = http.count(http.upload_survey);
    if !status.is_success() {
        assert_eq!(
            after, before,
            "a refused upload stored photos: {status} {body}"
        );
    }
    assert_eq!(http.temp_files(), 0, "an upload left temp files: {status}");
}

/// Arbitrary bytes as a COCO import into the survey holding [`PHOTO`].
pub fn coco_import(data: &[u8]) {
    let http = Http::get();
    let (status, body) = http.send(
        &format!("/v1/surveys/{}/detections", http.import_survey),
        "application/json",
        data.to_vec(),
    );
    check_answer("import", status, &body);
}

/// A small valid JPEG.
pub fn tiny_jpeg() -> Vec<u8> {
    let (w, h) = PHOTO_SIZE;
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 90]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Jpeg).unwrap();
    out.into_inner()
}

/// A multipart body of `file` parts with [`BOUNDARY`].
pub fn multipart(files: &[(&str, &[u8])]) -> Vec<u8> {
    let mut body = Vec::new();
    for (name, bytes) in files {
        body.extend_from_slice(
            format!(
                "--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\nContent-Type: image/jpeg\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    body
}

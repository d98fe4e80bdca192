//! Shared test helpers: an in-process app driven with `oneshot`, a real server process, and
//! image makers (clean, broken and hostile).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use axum::Router;
use http_body_util::BodyExt;
use serde_json::{json, Value};
use tower::ServiceExt;

use trestle::config::Config;
use trestle::Service;

pub struct TestApp {
    pub dir: tempfile::TempDir,
    pub router: Router,
    pub admin: String,
    pub service: Service,
}

pub struct Reply {
    pub status: StatusCode,
    pub headers: axum::http::HeaderMap,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
    /// The error code of an error body.
    pub fn code(&self) -> String {
        self.json()["error"]["code"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    }
}

/// A config for tests: data in `dir`, the repository's models, no rate limit unless asked.
pub fn test_config(dir: &Path) -> Config {
    let mut config = Config {
        data_dir: dir.to_path_buf(),
        ..Config::default()
    };
    config.models.dir = repo().join("models");
    config.models.onnxruntime = repo().join(".deps/onnxruntime/libonnxruntime.so.1.31.1");
    config.rate_limit.per_second = 0.0;
    config.queue.poll_interval_ms = 50;
    config.queue.backoff_base_ms = 50;
    config
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

impl TestApp {
    pub async fn start() -> Self {
        Self::start_with(|_| {}).await
    }

    pub async fn start_with(edit: impl FnOnce(&mut Config)) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let mut config = test_config(dir.path());
        edit(&mut config);
        let service = Service::start(config).await.unwrap();
        let admin = service
            .new_admin_key
            .clone()
            .expect("first start makes an admin key");
        let router = service.router();
        Self {
            dir,
            router,
            admin,
            service,
        }
    }

    pub async fn send(&self, request: Request<Body>) -> Reply {
        let response = self.router.clone().oneshot(request).await.unwrap();
        let status = response.status();
        let headers = response.headers().clone();
        let body = response
            .into_body()
            .collect()
            .await
            .unwrap()
            .to_bytes()
            .to_vec();
        Reply {
            status,
            headers,
            body,
        }
    }

    pub async fn call(
        &self,
        method: Method,
        uri: &str,
        key: Option<&str>,
        body: Option<Value>,
    ) -> Reply {
        let mut builder = Request::builder().method(method).uri(uri);
        if let Some(key) = key {
            builder = builder.header(header::AUTHORIZATION, format!("Bearer {key}"));
        }
        let request = match body {
            Some(body) => builder
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from(body.to_string()))
                .unwrap(),
            None => builder.body(Body::empty()).unwrap(),
        };
        self.send(request).await
    }

    pub async fn get(&self, uri: &str) -> Reply {
        self.call(Method::GET, uri, Some(&self.admin.clone()), None)
            .await
    }

    pub async fn post(&self, uri: &str, body: Value) -> Reply {
        self.call(Method::POST, uri, Some(&self.admin.clone()), Some(body))
            .await
    }

    pub async fn upload_as(&self, key: &str, survey_id: i64, files: &[(&str, &[u8])]) -> Reply {
        let (boundary, body) = multipart(files);
        let request = Request::builder()
            .method(Method::POST)
            .uri(format!("/v1/surveys/{survey_id}/images"))
            .header(header::AUTHORIZATION, format!("Bearer {key}"))
            .header(
                header::CONTENT_TYPE,
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(Body::from(body))
            .unwrap();
        self.send(request).await
    }

    pub async fn upload(&self, survey_id: i64, files: &[(&str, &[u8])]) -> Reply {
        self.upload_as(&self.admin.clone(), survey_id, files).await
    }

    /// A new asset: its id.
    pub async fn new_asset(&self, name: &str) -> i64 {
        let asset = self.post("/v1/assets", json!({"name": name})).await;
        assert_eq!(asset.status, StatusCode::CREATED, "{:?}", asset.json());
        asset.json()["id"].as_i64().unwrap()
    }

    /// A new asset with one survey: (asset_id, survey_id).
    pub async fn asset_with_survey(&self, name: &str) -> (i64, i64) {
        let asset_id = self.new_asset(name).await;
        let survey = self
            .post(
                &format!("/v1/assets/{asset_id}/surveys"),
                json!({"name": "flight 1", "captured_on": "2026-05-01", "source": "uav"}),
            )
            .await;
        assert_eq!(survey.status, StatusCode::CREATED, "{:?}", survey.json());
        (asset_id, survey.json()["id"].as_i64().unwrap())
    }

    pub async fn key_with(&self, scopes: &[&str], assets: Option<Vec<i64>>) -> String {
        let reply = self
            .post(
                "/v1/keys",
                json!({"name": "test", "scopes": scopes, "asset_ids": assets}),
            )
            .await;
        assert_eq!(reply.status, StatusCode::CREATED, "{:?}", reply.json());
        reply.json()["key"].as_str().unwrap().to_string()
    }

    /// Waits until the asset has no unfinished task. The deadline only guards against a hang:
    /// on a 2-core AVX2 machine, detection and indexing of the 20 real photos of
    /// `real_inspection_photos_are_ingested` took over 60 s with other tests beside it (50 s
    /// for that test alone).
    pub async fn wait_idle(&self, asset_id: i64) -> Value {
        let deadline = Instant::now() + scaled(Duration::from_secs(300));
        loop {
            let progress = self
                .get(&format!("/v1/assets/{asset_id}/progress"))
                .await
                .json();
            if progress["tasks_pending"] == 0 {
                return progress;
            }
            assert!(
                Instant::now() < deadline,
                "tasks did not finish: {progress}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

pub use trestle_lab::bench::multipart;

/// A textured RGB image, different for every seed (so uploads are not duplicates).
pub fn picture(w: u32, h: u32, seed: u32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        let v = x
            .wrapping_mul(31)
            .wrapping_add(y.wrapping_mul(17))
            .wrapping_add(seed.wrapping_mul(101));
        image::Rgb([
            (v % 251) as u8,
            ((x ^ y ^ seed) % 256) as u8,
            ((x + seed) % 256) as u8,
        ])
    })
}

pub fn jpeg(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
        .encode_image(&picture(w, h, seed))
        .unwrap();
    out.into_inner()
}

pub fn png(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    picture(w, h, seed)
        .write_to(&mut out, image::ImageFormat::Png)
        .unwrap();
    out.into_inner()
}

pub fn tiff(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    picture(w, h, seed)
        .write_to(&mut out, image::ImageFormat::Tiff)
        .unwrap();
    out.into_inner()
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut tagged = kind.to_vec();
    tagged.extend_from_slice(data);
    out.extend_from_slice(&tagged);
    out.extend_from_slice(&crc32(&tagged).to_be_bytes());
}

/// A tiny PNG whose header claims `w`×`h` pixels: a decompression bomb's calling card.
pub fn png_bomb(w: u32, h: u32) -> Vec<u8> {
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    png_chunk(&mut out, b"IHDR", &ihdr);
    png_chunk(
        &mut out,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// A JPEG carrying EXIF (time, GPS, camera, orientation) and a DJI XMP packet.
pub fn jpeg_with_metadata(w: u32, h: u32, seed: u32, orientation: u16) -> Vec<u8> {
    use exif::{Field, In, Rational, Tag, Value as V};
    let ascii = |s: &str| V::Ascii(vec![s.as_bytes().to_vec()]);
    let dms = |d: u32, m: u32, s_milli: u32| {
        V::Rational(vec![
            Rational::from((d, 1)),
            Rational::from((m, 1)),
            Rational::from((s_milli, 1000)),
        ])
    };
    let fields = vec![
        Field {
            tag: Tag::Make,
            ifd_num: In::PRIMARY,
            value: ascii("DJI"),
        },
        Field {
            tag: Tag::Model,
            ifd_num: In::PRIMARY,
            value: ascii("FC6310"),
        },
        Field {
            tag: Tag::Orientation,
            ifd_num: In::PRIMARY,
            value: V::Short(vec![orientation]),
        },
        Field {
            tag: Tag::DateTimeOriginal,
            ifd_num: In::PRIMARY,
            value: ascii("2026:05:01 10:11:12"),
        },
        Field {
            tag: Tag::GPSLatitudeRef,
            ifd_num: In::PRIMARY,
            value: ascii("N"),
        },
        Field {
            tag: Tag::GPSLatitude,
            ifd_num: In::PRIMARY,
            value: dms(47, 30, 36_000),
        },
        Field {
            tag: Tag::GPSLongitudeRef,
            ifd_num: In::PRIMARY,
            value: ascii("W"),
        },
        Field {
            tag: Tag::GPSLongitude,
            ifd_num: In::PRIMARY,
            value: dms(8, 15, 0),
        },
        Field {
            tag: Tag::GPSAltitudeRef,
            ifd_num: In::PRIMARY,
            value: V::Byte(vec![0]),
        },
        Field {
            tag: Tag::GPSAltitude,
            ifd_num: In::PRIMARY,
            value: V::Rational(vec![Rational::from((4215, 10))]),
        },
    ];
    let mut writer = exif::experimental::Writer::new();
    for f in &fields {
        writer.push_field(f);
    }
    let mut tiff = std::io::Cursor::new(Vec::new());
    writer.write(&mut tiff, false).unwrap();
    let tiff = tiff.into_inner();
    let xmp = br#"http://ns.adobe.com/xap/1.0/ <x:xmpmeta><rdf:Description drone-dji:GimbalRollDegree="+0.00" drone-dji:GimbalYawDegree="-12.50" drone-dji:GimbalPitchDegree="-89.90"/></x:xmpmeta>"#;
    let mut xmp = xmp.to_vec();
    xmp[28] = 0; // the namespace ends with NUL
    let plain = jpeg(w, h, seed);
    let mut out = plain[..2].to_vec();
    for (prefix, payload) in [(&b"Exif\0\0"[..], &tiff[..]), (&b""[..], &xmp[..])] {
        let len = (2 + prefix.len() + payload.len()) as u16;
        out.extend_from_slice(&[0xFF, 0xE1]);
        out.extend_from_slice(&len.to_be_bytes());
        out.extend_from_slice(prefix);
        out.extend_from_slice(payload);
    }
    out.extend_from_slice(&plain[2..]);
    out
}

/// Where a `Server` writes its stderr, in its data dir.
const SERVER_LOG: &str = "server.log";

/// The real `trestle` binary serving on a free port.
pub struct Server {
    pub child: Child,
    pub remote: Remote,
}

/// Where a server answers, and the admin key: what a client needs.
#[derive(Clone)]
pub struct Remote {
    pub base: String,
    pub key: String,
    pub data_dir: PathBuf,
    /// The server's task lease (`TRESTLE_QUEUE__LEASE_SECS`, default 60 s).
    pub lease: Duration,
}

impl std::ops::Deref for Server {
    type Target = Remote;
    fn deref(&self) -> &Remote {
        &self.remote
    }
}

impl Server {
    pub fn start(data_dir: &Path, env: &[(&str, &str)]) -> Self {
        let mut command = Command::new(env!("CARGO_BIN_EXE_trestle"));
        command
            .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
            .arg(data_dir)
            .current_dir(repo())
            .env("TRESTLE_RATE_LIMIT__PER_SECOND", "0")
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            // Warnings and errors go to <data-dir>/server.log (see `log_tail`); with
            // TEST_SERVER_LOGS=1 beside the test's own output instead.
            .stderr(if std::env::var_os("TEST_SERVER_LOGS").is_some() {
                Stdio::inherit()
            } else {
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(data_dir.join(SERVER_LOG))
                    .map_or_else(|_| Stdio::null(), Stdio::from)
            });
        let mut lease_secs = trestle::config::Config::default().queue.lease_secs;
        for (k, v) in env {
            command.env(k, v);
            if *k == "TRESTLE_QUEUE__LEASE_SECS" {
                lease_secs = v.parse().unwrap();
            }
        }
        let mut child = command.spawn().expect("start trestle");
        let stdout = child.stdout.take().unwrap();
        let mut lines = BufReader::new(stdout).lines();
        let base = loop {
            let line = lines
                .next()
                .expect("trestle exited before listening")
                .unwrap();
            if let Some(addr) = line.strip_prefix("listening on ") {
                break addr.trim().to_string();
            }
        };
        std::thread::spawn(move || for _ in lines {});
        let key = std::fs::read_to_string(data_dir.join("admin.key"))
            .unwrap()
            .trim()
            .to_string();
        Self {
            child,
            remote: Remote {
                base,
                key,
                data_dir: data_dir.to_path_buf(),
                lease: Duration::from_secs(lease_secs),
            },
        }
    }

    pub fn kill9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Remote {
    /// The end of what the servers of this data dir logged: for a failure's message.
    pub fn log_tail(&self) -> String {
        let log = std::fs::read_to_string(self.data_dir.join(SERVER_LOG)).unwrap_or_default();
        let start = log.len().saturating_sub(4000);
        let start = (start..log.len())
            .find(|&i| log.is_char_boundary(i))
            .unwrap_or(log.len());
        format!("server log (end):\n{}", &log[start..])
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn get_json(&self, path: &str) -> Value {
        let r = client()
            .get(self.url(path))
            .bearer_auth(&self.key)
            .send()
            .await
            .unwrap();
        r.json().await.unwrap()
    }

    pub async fn post_json(&self, path: &str, body: Value) -> Value {
        let r = client()
            .post(self.url(path))
            .bearer_auth(&self.key)
            .json(&body)
            .send()
            .await
            .unwrap();
        r.json().await.unwrap()
    }

    /// Posts photos to a survey; Err when the server is gone.
    pub async fn upload(
        &self,
        survey: i64,
        files: &[(&str, &[u8])],
    ) -> reqwest::Result<reqwest::Response> {
        let (boundary, body) = multipart(files);
        client()
            .post(self.url(&format!("/v1/surveys/{survey}/images")))
            .bearer_auth(&self.key)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
    }

    /// A new asset with one survey; returns the survey id.
    pub async fn new_survey(&self) -> i64 {
        let asset = self
            .post_json("/v1/assets", json!({"name": "bridge"}))
            .await;
        let survey = self
            .post_json(
                &format!("/v1/assets/{}/surveys", asset["id"]),
                json!({"name": "s", "captured_on": "2026-01-01", "source": "uav"}),
            )
            .await;
        survey["id"].as_i64().unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap()
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(bytes))
}

/// Real inspection photos, when ../shared/data is there.
pub fn shared_photos(sub: &str, n: usize) -> Option<Vec<(String, Vec<u8>)>> {
    let dir = repo().join("../shared/data").join(sub);
    let mut paths: Vec<_> = std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    paths.sort();
    let photos: Vec<_> = paths
        .into_iter()
        .filter(|p| {
            p.extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("jpg") || e.eq_ignore_ascii_case("png"))
        })
        .take(n)
        .map(|p| {
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    (!photos.is_empty()).then_some(photos)
}

/// A simulated UAV survey uploaded to a new asset with its truth detections imported, all
/// tasks finished: (asset id, survey id, the simulation's folder).
pub async fn simulated_asset(
    app: &TestApp,
    photos: usize,
    seed: u64,
) -> (i64, i64, tempfile::TempDir) {
    let sim = simulated_flight(photos, seed).await;
    let asset = app.new_asset("simulated").await;
    let names: Vec<String> = (1..=photos).map(|i| format!("uav_{i:04}.jpg")).collect();
    let survey = external_survey(app, asset, sim.path(), &names, "2024-05-01").await;
    (asset, survey, sim)
}

/// Uploads the named photos of a simulation into a new `detection: external` survey, imports
/// the truth for them and waits for every task: the survey id.
pub async fn external_survey(
    app: &TestApp,
    asset: i64,
    sim: &Path,
    names: &[String],
    captured_on: &str,
) -> i64 {
    external_survey_of(app, asset, sim, names, captured_on, "uav").await
}

/// [`external_survey`] with the survey's `source` (`uav` or `manual`).
pub async fn external_survey_of(
    app: &TestApp,
    asset: i64,
    sim: &Path,
    names: &[String],
    captured_on: &str,
    source: &str,
) -> i64 {
    let survey = app
        .post(
            &format!("/v1/assets/{asset}/surveys"),
            json!({"name": captured_on, "captured_on": captured_on, "source": source, "detection": "external"}),
        )
        .await
        .json()["id"]
        .as_i64()
        .unwrap();
    let bytes: Vec<(String, Vec<u8>)> = names
        .iter()
        .map(|n| {
            (
                n.clone(),
                std::fs::read(sim.join("photos").join(n)).unwrap(),
            )
        })
        .collect();
    let files: Vec<(&str, &[u8])> = bytes
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let up = app.upload(survey, &files).await;
    assert_eq!(up.status, StatusCode::CREATED, "{:?}", up.json());
    let truth: trestle_core::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.join("truth.json")).unwrap()).unwrap();
    let import = app
        .post(
            &format!("/v1/surveys/{survey}/detections"),
            serde_json::to_value(&truth).unwrap(),
        )
        .await;
    assert_eq!(import.status, StatusCode::ACCEPTED, "{:?}", import.json());
    app.wait_idle(asset).await;
    survey
}

/// Simulates a small UAV survey (800×600 photos) into `dir`.
/// A simulated UAV flight in a new temporary folder (photos `uav_0001.jpg`, … and truth).
pub async fn simulated_flight(photos: usize, seed: u64) -> tempfile::TempDir {
    let sim = tempfile::tempdir().unwrap();
    let dir = sim.path().to_path_buf();
    tokio::task::spawn_blocking(move || simulate_uav(&dir, photos, seed))
        .await
        .unwrap();
    sim
}

pub fn simulate_uav(dir: &Path, photos: usize, seed: u64) {
    simulate_uav_listing(dir, photos, seed, 0.15);
}

/// Every pair of the flight `simulated_flight(photos, seed)` whose footprints overlap at all.
pub async fn flight_overlaps(photos: usize, seed: u64) -> trestle_lab::eval::OverlapTruth {
    let sim = tempfile::tempdir().unwrap();
    let dir = sim.path().to_path_buf();
    tokio::task::spawn_blocking(move || simulate_uav_listing(&dir, photos, seed, 1e-6))
        .await
        .unwrap();
    serde_json::from_slice(&std::fs::read(sim.path().join("overlaps.json")).unwrap()).unwrap()
}

/// A flight listing the pairs that share at least `min_overlap` of the smaller footprint.
fn simulate_uav_listing(dir: &Path, photos: usize, seed: u64, min_overlap: f64) {
    simulate_uav_with(dir, photos, seed, min_overlap, (0.7, 0.6));
}

/// A flight with the given forward and side overlap between neighbouring photos.
pub fn simulate_uav_with(
    dir: &Path,
    photos: usize,
    seed: u64,
    min_overlap: f64,
    (forward_overlap, side_overlap): (f64, f64),
) {
    let options = trestle_lab::simulate::Options {
        mode: trestle_lab::simulate::Mode::Uav,
        out: dir.to_path_buf(),
        photos,
        seed,
        width: 800,
        height: 600,
        forward_overlap,
        side_overlap,
        years: 1,
        min_overlap,
        source: vec![],
        source_root: std::path::PathBuf::new(),
        source_mm_per_px: 1.0,
        layout: trestle_lab::simulate::Layout::Grid,
        passes: 1,
    };
    trestle_lab::simulate::run(&options).unwrap();
}

/// Uploads one photo to a new asset's `detection: model` survey and waits for every task: the
/// image id and its detections.
pub async fn detections_of(app: &TestApp, name: &str, photo: &[u8]) -> (i64, Value) {
    let (asset, survey) = app.asset_with_survey("Bridge").await;
    let r = app.upload(survey, &[(name, photo)]).await;
    assert_eq!(r.status, StatusCode::CREATED, "{:?}", r.json());
    let image_id = r.json()["files"][0]["image_id"].as_i64().unwrap();
    app.wait_idle(asset).await;
    let list = app
        .get(&format!("/v1/images/{image_id}/detections"))
        .await
        .json();
    (image_id, list)
}

/// A new asset with a survey of the simulated photos in `sim`, their truth detections imported
/// (`detection: external`); returns the asset id.
pub async fn import_survey(server: &Server, sim: &Path) -> i64 {
    let asset = server
        .post_json("/v1/assets", serde_json::json!({"name": "bridge"}))
        .await["id"]
        .as_i64()
        .unwrap();
    let survey = server
        .post_json(
            &format!("/v1/assets/{asset}/surveys"),
            serde_json::json!({"name": "s", "captured_on": "2024-05-01", "source": "uav", "detection": "external"}),
        )
        .await["id"]
        .as_i64()
        .unwrap();
    let truth: trestle_core::coco::CocoFile =
        serde_json::from_slice(&std::fs::read(sim.join("truth.json")).unwrap()).unwrap();
    let photos: Vec<(String, Vec<u8>)> = truth
        .images
        .iter()
        .map(|i| {
            (
                i.file_name.clone(),
                std::fs::read(sim.join("photos").join(&i.file_name)).unwrap(),
            )
        })
        .collect();
    let files: Vec<(&str, &[u8])> = photos
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let r = server.upload(survey, &files).await.unwrap();
    let status = r.status();
    assert!(
        status.is_success(),
        "the survey's photos were refused: {status} {}\n{}",
        r.text().await.unwrap_or_default(),
        server.log_tail()
    );
    let r = client()
        .post(server.url(&format!("/v1/surveys/{survey}/detections")))
        .bearer_auth(&server.key)
        .json(&truth)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    asset
}

/// How many times slower this machine runs now than the one the tests' time limits were set
/// on (a quiet 2-core Intel Xeon), never below 1: a fixed CPU workload timed
/// once per test binary, the median of three. A machine that is slower, or shares its cores
/// with other tests or a CPU hog, gets limits that much longer.
pub fn speed_factor() -> f64 {
    const WORKLOAD_STEPS: u64 = 20_000_000;
    static FACTOR: std::sync::OnceLock<f64> = std::sync::OnceLock::new();
    *FACTOR.get_or_init(|| {
        // An integer loop in this (unoptimised) test crate, like the service's own code in a
        // debug build; REFERENCE_SECS is its median on a quiet 2-core Intel Xeon of the
        // project's kind.
        const REFERENCE_SECS: f64 = 0.075;
        let mut times: Vec<f64> = (0..3)
            .map(|_| {
                let started = Instant::now();
                let mut x = std::hint::black_box(0x9e37_79b9_7f4a_7c15u64);
                let mut sum = 0u64;
                for _ in 0..WORKLOAD_STEPS {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    sum = sum.wrapping_add(x);
                }
                std::hint::black_box(sum);
                started.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let factor = (times[1] / REFERENCE_SECS).max(1.0);
        eprintln!(
            "speed factor of this machine now: {factor:.2} ({:.3} s for the workload)",
            times[1]
        );
        factor
    })
}

/// `limit` scaled by [`speed_factor`].
pub fn scaled(limit: Duration) -> Duration {
    limit.mul_f64(speed_factor())
}

/// One look at a server's queue, read from its database (WAL: readers never block it).
struct QueueLook {
    /// Unfinished tasks: enqueued or processing.
    pending: Vec<trestle::store::tasks::Task>,
    /// Tasks that ended (succeeded, failed or canceled), over the whole table.
    finished: i64,
    now_ms: i64,
}

async fn look_at_queue(pool: &sqlx::SqlitePool) -> QueueLook {
    let pending = sqlx::query_as(
        "SELECT * FROM tasks WHERE status IN ('enqueued', 'processing') ORDER BY id",
    )
    .fetch_all(pool)
    .await
    .unwrap();
    let finished = sqlx::query_scalar(
        "SELECT COUNT(*) FROM tasks WHERE status IN ('succeeded', 'failed', 'canceled')",
    )
    .fetch_one(pool)
    .await
    .unwrap();
    QueueLook {
        pending,
        finished,
        now_ms: chrono::Utc::now().timestamp_millis(),
    }
}

/// What a stuck wait prints: every unfinished task with its lease, then the server's log.
fn queue_report(remote: &Remote, look: &QueueLook) -> String {
    queue_summary(look, remote.lease) + &remote.log_tail()
}

/// Every unfinished task (the first 40) with its attempts, lease and last heartbeat.
fn queue_summary(look: &QueueLook, lease: Duration) -> String {
    let lease_ms = lease.as_millis() as i64;
    let ago = |t: i64| format!("{:+.1} s", (t - look.now_ms) as f64 / 1000.0);
    let mut out = format!(
        "{} unfinished tasks, {} finished (times relative to now; lease {} s):\n",
        look.pending.len(),
        look.finished,
        lease_ms / 1000
    );
    for t in look.pending.iter().take(40) {
        out += &format!(
            "  task {} {} {} attempts {}/{} run_after {} lease_owner {} lease_until {} last heartbeat {} started {} error {:?}\n",
            t.id,
            t.kind,
            t.status,
            t.attempts,
            t.max_attempts,
            ago(t.run_after),
            t.lease_owner.as_deref().unwrap_or("-"),
            t.lease_until.map_or("-".into(), ago),
            t.lease_until.map_or("-".into(), |u| ago(u - lease_ms)),
            t.started_at.map_or("-".into(), ago),
            t.error,
        );
    }
    out
}

/// What counts as movement: the finished count, and each unfinished task with its lease (a claim
/// sets it, a heartbeat moves it).
type QueueState = (i64, Vec<(i64, Option<i64>)>);

/// Since when a due task has waited while nothing ran, and since when nothing moved.
#[derive(Default)]
struct Watch {
    seen: Option<QueueState>,
    progress_at: Option<Instant>,
    idle_since: Option<Instant>,
    finished: i64,
    finished_at: Option<Instant>,
    /// Whether a minute without a finished task was reported (the old guard failed there).
    told_slow: bool,
}

impl Watch {
    /// Takes in one look; why the queue is stuck, if it is.
    fn judge(&mut self, look: &QueueLook, lease: Duration) -> Option<String> {
        let now = Instant::now();
        let state = (
            look.finished,
            look.pending.iter().map(|t| (t.id, t.lease_until)).collect(),
        );
        if self.seen.as_ref() != Some(&state) {
            self.seen = Some(state);
            self.progress_at = Some(now);
        }
        if self.finished_at.is_none() || look.finished != self.finished {
            self.finished = look.finished;
            self.finished_at = Some(now);
            self.told_slow = false;
        }
        // Where the old guard (no task finished for a minute) failed: said, not failed, so
        // that a log shows whether the work was slow (tasks running and heartbeating) or stuck.
        if !self.told_slow && now - self.finished_at.unwrap_or(now) > Duration::from_secs(60) {
            self.told_slow = true;
            eprintln!("no task finished for a minute (slow, not stuck, while they heartbeat):");
            eprintln!("{}", queue_summary(look, lease));
        }
        let lease = scaled(lease);
        let processing: Vec<_> = look
            .pending
            .iter()
            .filter(|t| t.status == "processing")
            .collect();
        // A running task heartbeats every third of its lease; one whose lease ran out a whole
        // lease ago was neither renewed nor reaped.
        let lease_ms = lease.as_millis() as i64;
        if let Some(t) = processing
            .iter()
            .find(|t| t.lease_until.is_some_and(|u| u + lease_ms < look.now_ms))
        {
            return Some(format!(
                "task {} ({}) kept its expired lease for over a lease period: no heartbeat, no reaper",
                t.id, t.kind
            ));
        }
        // Idle workers claim due work within their poll interval; due work that nobody claims
        // for a whole lease period while nothing runs is a stall (a lost wake-up, or a task
        // that recovery left unclaimable).
        let due = look
            .pending
            .iter()
            .find(|t| t.status == "enqueued" && t.run_after <= look.now_ms);
        match due {
            Some(t) if processing.is_empty() => {
                let since = *self.idle_since.get_or_insert(now);
                if now - since > lease {
                    return Some(format!(
                        "task {} ({}) has been due for {:?} and nothing runs",
                        t.id,
                        t.kind,
                        now - since
                    ));
                }
            }
            _ => self.idle_since = None,
        }
        // The backstop: no task finished, was claimed or heartbeat for this long.
        let still = now - self.progress_at.unwrap_or(now);
        (still > scaled(Duration::from_secs(180))).then(|| {
            format!("no progress for {still:?}: no task finished, was claimed or heartbeat")
        })
    }
}

/// Waits until no task is left, judging progress rather than wall time: a task finishing, a
/// task claimed or a running task's heartbeat is progress (a long run leaves minutes of queued
/// work, and the overlap-graph closure adds work as it goes: neither is a hang). It fails on a
/// stall ([`stuck`]), with every unfinished task and the end of the server's log.
pub async fn wait_all_finished(remote: &Remote) -> Value {
    let db = trestle::store::Db::open(&remote.data_dir.join("trestle.db"))
        .await
        .unwrap();
    let pool = db.sqlite().clone();
    let mut watch = Watch::default();
    loop {
        let look = look_at_queue(&pool).await;
        if look.pending.is_empty() {
            pool.close().await;
            return remote.get_json("/v1/tasks?limit=1000").await;
        }
        if let Some(why) = watch.judge(&look, remote.lease) {
            panic!("the queue is stuck: {why}\n{}", queue_report(remote, &look));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

pub fn files_under(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.file_type().unwrap().is_dir() {
                stack.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out
}

impl Server {
    /// Waits up to `limit` for the process to end by itself; its exit code, None if it still runs.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<i32> {
        let started = Instant::now();
        while started.elapsed() < limit {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Some(status.code().unwrap_or(-1));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

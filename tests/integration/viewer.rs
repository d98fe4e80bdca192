//! The web viewer end to end in headless Chromium (Debian's chromium and chromium-driver, which
//! `scripts/bootstrap --test` installs), driven over WebDriver: paste a key, pick the asset,
//! see each chain once, open the largest chain and its view, open one of its photos and its
//! overlay. Screenshots land in target/test-artifacts/.

use crate::common;

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use base64::Engine;
use common::*;
use serde_json::{json, Value};

const CHROMIUM: &str = "/usr/bin/chromium";
const CHROMEDRIVER: &str = "/usr/bin/chromedriver";
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

struct Driver {
    child: Child,
    base: String,
    session: String,
    http: reqwest::Client,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Driver {
    async fn start() -> Self {
        for tool in [CHROMIUM, CHROMEDRIVER] {
            assert!(
                std::path::Path::new(tool).exists(),
                "{tool} is missing: run scripts/bootstrap --test (it installs chromium and chromium-driver)"
            );
        }
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new(CHROMEDRIVER)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        let base = format!("http://127.0.0.1:{port}");
        let http = reqwest::Client::new();
        let started = Instant::now();
        while http.get(format!("{base}/status")).send().await.is_err() {
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "chromedriver did not start"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let mut driver = Self {
            child,
            base,
            session: String::new(),
            http,
        };
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {"binary": CHROMIUM, "args": [
                "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1100"]}}}});
        let r = driver.post("/session", caps).await;
        driver.session = r["sessionId"].as_str().expect("a session").to_string();
        driver
    }

    async fn call(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> Value {
        let url = if path == "/session" {
            format!("{}{path}", self.base)
        } else {
            format!("{}/session/{}{path}", self.base, self.session)
        };
        let mut req = self.http.request(method, url);
        if let Some(b) = body {
            req = req.json(&b);
        }
        let v: Value = req.send().await.unwrap().json().await.unwrap();
        assert!(
            v["value"]["error"].is_null(),
            "webdriver {path}: {}",
            v["value"]
        );
        v.get("sessionId").map_or(v["value"].clone(), |_| v.clone())
    }

    async fn post(&self, path: &str, body: Value) -> Value {
        self.call(reqwest::Method::POST, path, Some(body)).await
    }

    async fn script(&self, script: &str) -> Value {
        self.post("/execute/sync", json!({"script": script, "args": []}))
            .await
    }

    async fn find(&self, css: &str) -> String {
        let v = self
            .post("/element", json!({"using": "css selector", "value": css}))
            .await;
        v[ELEMENT]
            .as_str()
            .unwrap_or_else(|| panic!("no element {css}: {v}"))
            .to_string()
    }

    async fn click(&self, css: &str) {
        let e = self.find(css).await;
        self.post(&format!("/element/{e}/click"), json!({})).await;
    }

    /// Waits until `script` returns true.
    async fn until(&self, what: &str, script: &str) {
        let started = Instant::now();
        loop {
            if self.script(script).await == Value::Bool(true) {
                return;
            }
            if started.elapsed() > Duration::from_secs(60) {
                let view = self.script("return document.body.dataset.view + ': ' + document.getElementById('main').innerText").await;
                panic!("timed out waiting for {what}; the page shows {view}");
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    async fn screenshot(&self, name: &str) {
        let dir = repo().join("target/test-artifacts");
        let v = self.call(reqwest::Method::GET, "/screenshot", None).await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().unwrap())
            .unwrap();
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), png).unwrap();
    }

    /// Goes to `url` and waits until `script` holds (`what` names it in the failure).
    async fn open(&self, url: &str, what: &str, script: &str) {
        self.post("/url", json!({ "url": url })).await;
        self.until(what, script).await;
    }

    /// Opens the viewer at `base` and gives it the key.
    async fn sign_in(&self, base: &str, key: &str) {
        self.open(
            &format!("{base}/ui/"),
            "the key prompt",
            "return document.body.dataset.view === 'nokey'",
        )
        .await;
        let input = self.find("#key").await;
        self.post(&format!("/element/{input}/value"), json!({"text": key}))
            .await;
        self.click("#save-key").await;
        self.until(
            "the asset list",
            "return document.body.dataset.view === 'assets'",
        )
        .await;
    }
}

#[tokio::test]
async fn an_inspector_clicks_from_asset_to_chain_to_photo() {
    let app = TestApp::start().await;
    let (asset, _, _sim) = simulated_asset(&app, 6, 5).await;
    let base = serve(&app).await;
    let chains = app.get(&format!("/v1/assets/{asset}/chains")).await.json();
    let mut expected: Vec<i64> = chains["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_i64().unwrap())
        .collect();
    expected.sort_unstable();
    assert!(!expected.is_empty());

    let d = Driver::start().await;
    d.sign_in(&base, &app.admin).await;
    d.click(&format!("a.asset-link[href='#/assets/{asset}']"))
        .await;
    d.until(
        "the asset page",
        "return document.body.dataset.view === 'asset'",
    )
    .await;
    // Each defect once.
    let shown = d
        .script("return [...document.querySelectorAll('#chains tbody tr')].map(r => Number(r.dataset.id))")
        .await;
    let mut shown: Vec<i64> = shown
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    shown.sort_unstable();
    assert_eq!(shown, expected, "the chains table lists each chain once");
    // Sorting by a column reorders the rows.
    d.click("#chains th:nth-child(2)").await;
    let first = d
        .script("return Number(document.querySelector('#chains tbody tr').dataset.id)")
        .await;
    assert_eq!(
        first.as_i64(),
        expected.last().copied(),
        "sorted by id, descending"
    );
    d.screenshot("viewer-asset.png").await;

    // The largest chain: its view, and every photo it appears in.
    let largest = chains["items"][0].clone();
    let id = largest["id"].as_i64().unwrap();
    d.click(&format!("#chains tbody tr[data-id='{id}']")).await;
    d.until(
        "the chain view",
        "const i = document.getElementById('chain-view'); return !!i && i.dataset.state === 'loaded' && i.naturalWidth > 0",
    )
    .await;
    let rows = d
        .script("return document.querySelectorAll('#occurrences tbody tr').length")
        .await;
    assert_eq!(rows.as_u64(), largest["size"].as_u64());
    d.screenshot("viewer-chain.png").await;

    d.click("a.image-link").await;
    d.until(
        "the photo overlay",
        "const i = document.getElementById('overlay'); return !!i && i.dataset.state === 'loaded' && i.naturalWidth > 0",
    )
    .await;
    let chain_link = d
        .script(&format!(
            "return [...document.querySelectorAll('#detections a')].some(a => a.getAttribute('href') === '#/chains/{id}')"
        ))
        .await;
    assert_eq!(
        chain_link,
        Value::Bool(true),
        "the photo links back to its chain"
    );
    d.screenshot("viewer-image.png").await;
    d.call(reqwest::Method::DELETE, "", None).await;
}

/// Serves the app's router on a local port: the base URL.
async fn serve(app: &TestApp) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let router = app.router.clone();
    tokio::spawn(async move { axum::serve(listener, router).await });
    base
}

#[tokio::test]
async fn the_asset_page_and_a_long_chain_read_at_a_glance() {
    // A flight with much overlap: the largest chain is seen in 8 photos or more.
    let app = TestApp::start().await;
    let sim = tempfile::tempdir().unwrap();
    let dir = sim.path().to_path_buf();
    let photos = 24;
    tokio::task::spawn_blocking(move || simulate_uav_with(&dir, photos, 3, 0.15, (0.85, 0.8)))
        .await
        .unwrap();
    let asset = app.new_asset("simulated").await;
    let names: Vec<String> = (1..=photos).map(|i| format!("uav_{i:04}.jpg")).collect();
    let survey = external_survey(&app, asset, sim.path(), &names, "2024-05-01").await;
    let chains = app
        .get(&format!("/v1/assets/{asset}/chains?limit=1000"))
        .await
        .json();
    let items = chains["items"].as_array().unwrap().clone();
    let longest = items
        .iter()
        .max_by_key(|c| c["size"].as_u64().unwrap())
        .unwrap()
        .clone();
    let long_id = longest["id"].as_i64().unwrap();
    assert!(
        longest["size"].as_u64().unwrap() >= 8,
        "the longest chain has {} occurrences",
        longest["size"]
    );
    let listed = app
        .get(&format!("/v1/surveys/{survey}/images?limit=100"))
        .await
        .json();
    let defects: std::collections::HashMap<i64, i64> = listed["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| (i["id"].as_i64().unwrap(), i["defects"].as_i64().unwrap()))
        .collect();
    assert_eq!(defects.len(), photos);
    // The listing counts each photo's defects: its detections, rulers and gauges left out.
    for (image, n) in &defects {
        let dets = app
            .get(&format!("/v1/images/{image}/detections"))
            .await
            .json();
        let expected = dets["items"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| !["ruler", "gauge", "column"].contains(&d["class"].as_str().unwrap()))
            .count() as i64;
        assert_eq!(*n, expected, "photo {image}");
    }
    assert!(defects.values().any(|&n| n > 0));

    let base = serve(&app).await;
    let d = Driver::start().await;
    d.sign_in(&base, &app.admin).await;
    d.open(
        &format!("{base}/ui/#/assets/{asset}"),
        "the asset page",
        "return document.body.dataset.view === 'asset'",
    )
    .await;
    // Every chain's thumbnail, every photo's tile with its count of defects, a dot per photo.
    d.until(
        "the chains' thumbnails",
        "const t = [...document.querySelectorAll('#chains img.thumb')]; return t.length > 0 && t.every(i => i.dataset.state === 'loaded' && i.naturalWidth > 0)",
    )
    .await;
    let thumbs = d
        .script("return document.querySelectorAll('#chains img.thumb').length")
        .await;
    assert_eq!(thumbs.as_u64(), Some(items.len() as u64));
    let tiles = d
        .script("return [...document.querySelectorAll('.tile')].map(t => [Number(t.getAttribute('href').split('/').pop()), Number(t.querySelector('.count').dataset.defects)])")
        .await;
    let tiles: Vec<(i64, i64)> = tiles
        .as_array()
        .unwrap()
        .iter()
        .map(|v| (v[0].as_i64().unwrap(), v[1].as_i64().unwrap()))
        .collect();
    assert_eq!(tiles.len(), photos);
    for (image, n) in &tiles {
        assert_eq!(defects.get(image), Some(n), "tile of photo {image}");
    }
    let dots = d
        .script("return document.querySelectorAll('#gps-plot circle').length")
        .await;
    assert_eq!(
        dots.as_u64(),
        Some(photos as u64),
        "a dot per photo with GPS"
    );
    // Filters: by class, then by survey.
    let classes: std::collections::BTreeSet<&str> =
        items.iter().map(|c| c["class"].as_str().unwrap()).collect();
    for class in &classes {
        d.script(&format!(
            "const s = document.getElementById('filter-class'); s.value = '{class}'; s.dispatchEvent(new Event('change')); return true"
        ))
        .await;
        let shown = d
            .script("return [...document.querySelectorAll('#chains tbody tr td:nth-child(3)')].map(td => td.textContent)")
            .await;
        let shown = shown.as_array().unwrap();
        let expected = items.iter().filter(|c| c["class"] == *class).count();
        assert_eq!(shown.len(), expected, "rows of class {class}");
        assert!(shown.iter().all(|v| v == class), "{shown:?}");
    }
    d.script("const s = document.getElementById('filter-class'); s.value = ''; s.dispatchEvent(new Event('change')); return true")
        .await;
    // Sorted by length: the first row is the longest defect.
    d.click("#chains th:nth-child(9)").await;
    let first = d
        .script("return Number(document.querySelector('#chains tbody tr').dataset.id)")
        .await;
    let longest_px = items
        .iter()
        .max_by(|a, b| {
            let l = |c: &Value| {
                c["growth"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|g| g["length_px"].as_f64().unwrap())
                    .fold(0.0, f64::max)
            };
            l(a).total_cmp(&l(b))
        })
        .unwrap()["id"]
        .as_i64();
    assert_eq!(
        first.as_i64(),
        longest_px,
        "sorted by length, longest first"
    );
    d.script("window.scrollTo(0, 0); return true").await;
    d.screenshot("viewer-asset-page.png").await;

    // The long chain: its view within the width limit, its photos highlighted on the plot.
    d.open(
        &format!("{base}/ui/#/chains/{long_id}"),
        "the chain view",
        "const i = document.getElementById('chain-view'); return !!i && i.dataset.state === 'loaded' && i.naturalWidth > 0",
    )
    .await;
    let width = d
        .script("return document.getElementById('chain-view').naturalWidth")
        .await;
    assert!(width.as_u64().unwrap() <= 4 * 360 + 5 * 8, "{width}");
    let on = d
        .script("return document.querySelectorAll('#gps-plot circle.on').length")
        .await;
    assert_eq!(
        on.as_u64(),
        longest["images"].as_u64(),
        "the chain's photos"
    );
    d.screenshot("viewer-long-chain.png").await;
    let view = app.get(&format!("/v1/chains/{long_id}/view.png")).await;
    let dir = repo().join("target/test-artifacts");
    std::fs::write(dir.join("chain-view-long.png"), &view.body).unwrap();
    d.call(reqwest::Method::DELETE, "", None).await;
}

#[tokio::test]
async fn a_real_photos_overlay_reads_in_the_browser() {
    let data = repo().join("../shared/data/uav75/val_img");
    if !data.is_dir() {
        eprintln!("skipping: {} is absent", data.display());
        return;
    }
    // The bundled model on a real photo of one long crack (tests/integration/detection.rs checks that it
    // comes back as one detection); the screenshot stays in target/test-artifacts, because
    // the photo's licence keeps it out of the repository.
    let app = TestApp::start().await;
    let photo = std::fs::read(data.join("DSC00551.jpg")).unwrap();
    let (image, dets) = detections_of(&app, "DSC00551.jpg", &photo).await;
    let n = dets["items"].as_array().unwrap().len();
    assert!(n >= 1, "{dets}");

    let base = serve(&app).await;
    let d = Driver::start().await;
    d.sign_in(&base, &app.admin).await;
    d.open(
        &format!("{base}/ui/#/images/{image}"),
        "the photo overlay",
        "const i = document.getElementById('overlay'); return !!i && i.dataset.state === 'loaded' && i.naturalWidth > 0",
    )
    .await;
    let rows = d
        .script("return document.querySelectorAll('#detections tbody tr').length")
        .await;
    assert_eq!(rows.as_u64(), Some(n as u64));
    // The overlay keeps the photo's width and adds its legend strip below.
    let size = d
        .script("const i = document.getElementById('overlay'); return [i.naturalWidth, i.naturalHeight]")
        .await;
    assert_eq!(size[0].as_u64(), Some(512));
    assert!(size[1].as_u64().unwrap() > 512, "{size}");
    d.screenshot("viewer-real-overlay.png").await;
    d.call(reqwest::Method::DELETE, "", None).await;
}

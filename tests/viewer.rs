//! The web viewer end to end in headless Chromium (Debian's chromium and chromium-driver, which
//! `scripts/bootstrap --test` installs), driven over WebDriver: paste a key, pick the asset,
//! see each chain once, open the largest chain and its view, open one of its photos and its
//! overlay. Screenshots land in target/test-artifacts/.

mod common;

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
        let v = self.call(reqwest::Method::GET, "/screenshot", None).await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(v.as_str().unwrap())
            .unwrap();
        let dir = repo().join("target/test-artifacts");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), png).unwrap();
    }
}

#[tokio::test]
async fn an_inspector_clicks_from_asset_to_chain_to_photo() {
    let app = TestApp::start().await;
    let (asset, _, _sim) = simulated_asset(&app, 6, 5).await;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let router = app.router.clone();
    tokio::spawn(async move { axum::serve(listener, router).await });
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
    d.post("/url", json!({"url": format!("{base}/ui/")})).await;
    d.until(
        "the key prompt",
        "return document.body.dataset.view === 'nokey'",
    )
    .await;
    let input = d.find("#key").await;
    d.post(
        &format!("/element/{input}/value"),
        json!({"text": app.admin}),
    )
    .await;
    d.click("#save-key").await;
    d.until(
        "the asset list",
        "return document.body.dataset.view === 'assets'",
    )
    .await;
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
    d.click("#chains th:nth-child(1)").await;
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

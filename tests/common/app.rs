//! The in-process app, driven with `oneshot`, and its replies.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use axum::Router;
use http_body_util::BodyExt;
use serde_json::{json, Value};
use tower::ServiceExt;

use trestle::config::Config;
use trestle::Service;

use super::*;

pub struct TestApp {
    pub dir: tempfile::TempDir,
    pub router: Router,
    pub admin: String,
    pub service: Service,
}

#[derive(Debug)]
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
    config.store.url = store_url_for(dir);
    config.blobs.url = blobs_url_for(dir);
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

    /// The answer's status and headers, its body left unread (an event stream never ends).
    pub async fn head_of(&self, request: Request<Body>) -> (StatusCode, axum::http::HeaderMap) {
        let response = self.router.clone().oneshot(request).await.unwrap();
        (response.status(), response.headers().clone())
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

//! The service as the bench drives it: started on a free port with a variant's configuration,
//! then a survey created, its photos (and the truth's detections) posted over HTTP, its tasks
//! awaited and its export scored against the truth.

use super::*;

/// A multipart/form-data body of `file` parts, as the upload endpoint takes them, and its
/// boundary (random, so a photo's bytes cannot contain it by chance). The tests post with it too.
pub fn multipart<N: AsRef<str>, B: AsRef<[u8]>>(files: &[(N, B)]) -> (String, Vec<u8>) {
    let boundary = format!("trestle-bench-{}", uuid::Uuid::new_v4().simple());
    let mut body = Vec::new();
    for (name, bytes) in files {
        let name = name.as_ref();
        body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes());
        body.extend_from_slice(bytes.as_ref());
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (boundary, body)
}

pub(crate) struct Client {
    pub(crate) http: reqwest::Client,
    pub(crate) base: String,
    pub(crate) key: String,
}

impl Client {
    pub(crate) async fn send(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<Value>,
    ) -> anyhow::Result<Value> {
        let mut req = self
            .http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.key);
        if let Some(b) = body {
            req = req.json(&b);
        }
        let r = req.send().await?;
        let status = r.status();
        let v: Value = r.json().await?;
        anyhow::ensure!(status.is_success(), "{path}: {status} {v}");
        Ok(v)
    }

    pub(crate) async fn get(&self, path: &str) -> anyhow::Result<Value> {
        self.send(reqwest::Method::GET, path, None).await
    }

    /// Creates a resource (an asset, a survey) and returns its id.
    pub(crate) async fn create(&self, path: &str, body: Value) -> anyhow::Result<i64> {
        let created = self.send(reqwest::Method::POST, path, Some(body)).await?;
        created["id"]
            .as_i64()
            .ok_or_else(|| anyhow::anyhow!("{path}: no id in {created}"))
    }

    /// Posts the photos to the survey as one multipart upload; the caller reads the answer.
    pub(crate) async fn upload(
        &self,
        survey: i64,
        files: &[(String, Vec<u8>)],
    ) -> reqwest::Result<reqwest::Response> {
        let (boundary, body) = multipart(files);
        self.http
            .post(format!("{}/v1/surveys/{survey}/images", self.base))
            .bearer_auth(&self.key)
            .header(
                "content-type",
                format!("multipart/form-data; boundary={boundary}"),
            )
            .body(body)
            .send()
            .await
    }

    /// The asset's tasks not finished yet.
    pub(crate) async fn tasks_pending(&self, asset: i64) -> anyhow::Result<i64> {
        let p = self.get(&format!("/v1/assets/{asset}/progress")).await?;
        Ok(p["tasks_pending"].as_i64().unwrap_or(0))
    }
}

/// The service running in process on 127.0.0.1, with a client holding its admin key.
pub(crate) struct Running {
    pub(crate) service: Service,
    pub(crate) server: tokio::task::JoinHandle<std::io::Result<()>>,
    pub(crate) client: Client,
}

pub(crate) async fn serve(config: Config) -> anyhow::Result<Running> {
    let key_file = config.data_dir.join("admin.key");
    let service = Service::start(config).await?;
    let key = match service.new_admin_key.clone() {
        Some(k) => k,
        None => std::fs::read_to_string(&key_file)
            .map_err(|e| {
                anyhow::anyhow!(
                    "{}: {e} (the admin key of this data dir)",
                    key_file.display()
                )
            })?
            .trim()
            .to_string(),
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let base = format!("http://{}", listener.local_addr()?);
    let app = service.router();
    let server = tokio::spawn(async move { axum::serve(listener, app).await });
    let client = Client {
        http: reqwest::Client::builder()
            .timeout(Duration::from_secs(600))
            .build()?,
        base,
        key,
    };
    Ok(Running {
        service,
        server,
        client,
    })
}

impl Running {
    pub(crate) async fn stop(self) {
        self.server.abort();
        self.service.workers.shutdown().await;
    }
}

/// Uploads a simulated survey (each of its surveys) into a new asset named `name`, imports the
/// truth detections (or, with [`Detections::Model`], lets the models detect) and waits for
/// every task: the asset id and the photos uploaded.
pub(crate) async fn process(
    client: &Client,
    input: &Path,
    name: &str,
    truth: &CocoFile,
    detection: Detections,
) -> anyhow::Result<(i64, usize)> {
    let plan: Value = serde_json::from_slice(&std::fs::read(input.join("surveys.json"))?)?;
    let asset = client.create("/v1/assets", json!({"name": name})).await?;
    let mut photos = 0;
    for survey in plan["surveys"].as_array().into_iter().flatten() {
        let source = match detection {
            Detections::Truth => "external",
            Detections::Model => "model",
        };
        let body = json!({"name": survey["name"], "captured_on": survey["captured_on"], "source": survey["source"], "detection": source});
        let id = client
            .create(&format!("/v1/assets/{asset}/surveys"), body)
            .await?;
        let names: Vec<String> = survey["photos"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|n| n.as_str().map(str::to_string))
            .collect();
        for batch in names.chunks(10) {
            let files: Vec<(String, Vec<u8>)> = batch
                .iter()
                .map(|n| Ok((n.clone(), std::fs::read(input.join("photos").join(n))?)))
                .collect::<std::io::Result<_>>()?;
            let r = client.upload(id, &files).await?;
            anyhow::ensure!(r.status().is_success(), "upload: {}", r.status());
            photos += files.len();
        }
        if detection == Detections::Model {
            continue;
        }
        // This survey's share of the truth, as an import.
        let mine: std::collections::HashSet<&str> = names.iter().map(String::as_str).collect();
        let images: Vec<_> = truth
            .images
            .iter()
            .filter(|i| mine.contains(i.file_name.as_str()))
            .cloned()
            .collect();
        let ids: std::collections::HashSet<i64> = images.iter().map(|i| i.id).collect();
        let import = CocoFile {
            images,
            categories: truth.categories.clone(),
            annotations: truth
                .annotations
                .iter()
                .filter(|a| ids.contains(&a.image_id))
                .cloned()
                .collect(),
            ..CocoFile::default()
        };
        client
            .send(
                reqwest::Method::POST,
                &format!("/v1/surveys/{id}/detections"),
                Some(serde_json::to_value(&import)?),
            )
            .await?;
    }
    loop {
        if client.tasks_pending(asset).await? == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    Ok((asset, photos))
}

/// The asset's export scored against the truth.
pub(crate) async fn score(
    client: &Client,
    asset: i64,
    input: &Path,
    truth: &CocoFile,
) -> anyhow::Result<Report> {
    let export: CocoFile = serde_json::from_value(
        client
            .send(
                reqwest::Method::GET,
                &format!("/v1/assets/{asset}/export"),
                None,
            )
            .await?,
    )?;
    let overlaps: Option<OverlapTruth> = std::fs::read(input.join("overlaps.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    Ok(evaluate(truth, &export, overlaps.as_ref())?)
}

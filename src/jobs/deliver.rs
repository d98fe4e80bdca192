//! Webhooks: each event of the log (`store::events`) that a webhook takes becomes a `deliver`
//! task of the durable queue (`fan_out`, one unit of work per webhook that also moves its
//! cursor, so an event is queued once), and the task POSTs it to the webhook's URL, signed
//! with HMAC-SHA256 over the timestamp and the body. An answer other than 2xx, or none within
//! 10 s, is retried with the queue's backoff; every attempt is logged.

use std::sync::OnceLock;
use std::time::{Duration, Instant};

use async_trait::async_trait;
use hmac::{Hmac, Mac};
use http_body_util::Full;
use hyper_util::client::legacy::connect::HttpConnector;
use hyper_util::client::legacy::Client;
use hyper_util::rt::TokioExecutor;
use serde::{Deserialize, Serialize};
use sha2::Sha256;
use tokio_util::bytes::Bytes;
use tokio_util::sync::CancellationToken;

use super::{App, TaskContext, TaskError, TaskHandler, TaskKind};
use crate::store::events::{self, Event};
use crate::store::tasks::{self, Task};
use crate::store::webhooks::{self, Attempt};
use crate::store::{now_ms, StoreError};

/// The header that carries a delivery's signature: `t=<unix seconds>,v1=<hex HMAC-SHA256 of
/// "<t>.<body>" under the webhook's secret>`.
pub const SIGNATURE: &str = "trestle-signature";
const DEADLINE: Duration = Duration::from_secs(10);
/// Events read for one webhook at a time.
const BATCH: i64 = 200;

#[derive(Debug, Serialize, Deserialize)]
pub struct DeliverPayload {
    pub webhook_id: i64,
    pub event_id: i64,
}

type Https = hyper_rustls::HttpsConnector<HttpConnector>;

fn client() -> &'static Client<Https, Full<Bytes>> {
    static CLIENT: OnceLock<Client<Https, Full<Bytes>>> = OnceLock::new();
    CLIENT.get_or_init(|| {
        // ring, not aws-lc-rs: it builds without cmake. Its provider lacks the post-quantum
        // key exchange, which webhook receivers do not need.
        #[allow(deprecated)]
        let connector = hyper_rustls::HttpsConnectorBuilder::new()
            .with_provider_and_webpki_roots(rustls::crypto::ring::default_provider())
            .expect("the ring provider supports the default TLS versions")
            .https_or_http()
            .enable_http1()
            .build();
        Client::builder(TokioExecutor::new()).build(connector)
    })
}

/// `t=…,v1=…` for `body` sent at `t` (unix seconds).
pub fn signature(secret: &str, t: i64, body: &[u8]) -> String {
    let mut mac = Hmac::<Sha256>::new_from_slice(secret.as_bytes()).expect("HMAC takes any key");
    mac.update(format!("{t}.").as_bytes());
    mac.update(body);
    format!("t={t},v1={}", hex::encode(mac.finalize().into_bytes()))
}

/// A delivery's own task event (none are logged since migration 14; kept as a guard):
/// webhooks are not told of their deliveries.
fn is_delivery(e: &Event) -> bool {
    e.kind == "task" && e.data.contains("\"kind\":\"deliver\"")
}

/// Queues a delivery for every event each webhook takes since its cursor; how many.
pub async fn fan_out(app: &App) -> Result<usize, StoreError> {
    let mut queued = 0;
    for hook in webhooks::list(&app.db).await? {
        // The webhook hears what its key may see, while the key is live.
        let key = match crate::keys::live_by_id(&app.db, hook.key_id).await {
            Ok(key) => key,
            Err(crate::keys::Refusal::Store(e)) => return Err(e),
            Err(_) => continue,
        };
        let batch = events::after(
            &app.db,
            hook.cursor,
            hook.asset_id,
            key.allowed_assets(),
            BATCH,
        )
        .await?;
        let Some(last) = batch.last().map(|e| e.id) else {
            continue;
        };
        let kinds = hook.kind_list();
        let mut tx = app.db.write().await?;
        let mut n = 0;
        for e in batch.iter().filter(|e| !is_delivery(e)) {
            if kinds.as_ref().is_some_and(|k| !k.contains(&e.kind)) {
                continue;
            }
            let mut task = app.new_task(TaskKind::Deliver);
            task.payload = serde_json::json!(DeliverPayload {
                webhook_id: hook.id,
                event_id: e.id,
            });
            tasks::enqueue(&mut tx, &task).await?;
            n += 1;
        }
        if webhooks::advance(&mut tx, hook.id, hook.cursor, last).await? {
            tx.commit().await?;
            queued += n;
        } else {
            tx.rollback().await?;
        }
    }
    if queued > 0 {
        app.wake_workers();
    }
    Ok(queued)
}

/// Fans events out to the webhooks every `events.poll_ms`, until shutdown.
pub async fn fan_out_loop(app: App, stop: CancellationToken) {
    let mut tick = tokio::time::interval(Duration::from_millis(app.config.events.poll_ms.max(10)));
    loop {
        tokio::select! {
            _ = stop.cancelled() => return,
            _ = tick.tick() => {
                if let Err(e) = fan_out(&app).await {
                    tracing::warn!(error = %e, "queueing webhook deliveries failed");
                }
            }
        }
    }
}

/// POSTs `body` to `url`; the answer's status.
async fn post(url: &str, headers: &[(&str, String)], body: Vec<u8>) -> Result<u16, String> {
    let mut request = axum::http::Request::post(url)
        .header(axum::http::header::CONTENT_TYPE, "application/json")
        .header(
            axum::http::header::USER_AGENT,
            concat!("trestle/", env!("CARGO_PKG_VERSION")),
        );
    for (name, value) in headers {
        request = request.header(*name, value);
    }
    let request = request
        .body(Full::new(Bytes::from(body)))
        .map_err(|e| format!("not a URL to deliver to: {e}"))?;
    match tokio::time::timeout(DEADLINE, client().request(request)).await {
        Err(_) => Err(format!("no answer within {} s", DEADLINE.as_secs())),
        Ok(Err(e)) => Err(format!("could not deliver: {e}")),
        Ok(Ok(response)) => Ok(response.status().as_u16()),
    }
}

pub struct Deliver;

#[async_trait]
impl TaskHandler for Deliver {
    fn kind(&self) -> TaskKind {
        TaskKind::Deliver
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let payload: DeliverPayload = serde_json::from_str(&task.payload)
            .map_err(|e| TaskError::Input(format!("bad payload: {e}")))?;
        let db = &ctx.app.db;
        // A webhook deleted, or an event forgotten, meanwhile: nothing left to deliver.
        let (Some(hook), Some(event)) = (
            webhooks::get(db, payload.webhook_id).await?,
            events::get(db, payload.event_id).await?,
        ) else {
            return ctx.succeed(ctx.begin().await?, task).await;
        };
        let body = serde_json::to_vec(&serde_json::json!({
            "id": event.id,
            "event": event.kind,
            "data": serde_json::from_str::<serde_json::Value>(&event.data).unwrap_or_default(),
            "created_at": chrono::DateTime::from_timestamp_millis(event.created_at).unwrap_or_default(),
        }))
        .map_err(|e| TaskError::Input(e.to_string()))?;
        let t = now_ms() / 1000;
        let headers = [
            (SIGNATURE, signature(&hook.secret, t, &body)),
            ("trestle-event-id", event.id.to_string()),
            ("trestle-webhook-id", hook.id.to_string()),
        ];
        let started = Instant::now();
        let answer = post(&hook.url, &headers, body).await;
        let (status, error) = match &answer {
            Ok(s) => (Some(*s), None),
            Err(e) => (None, Some(e.as_str())),
        };
        webhooks::log(
            db,
            &Attempt {
                webhook_id: hook.id,
                event_id: event.id,
                attempt: task.attempts,
                status,
                error,
                duration_ms: started.elapsed().as_millis() as i64,
            },
        )
        .await?;
        match answer {
            Ok(s) if (200..300).contains(&s) => ctx.succeed(ctx.begin().await?, task).await,
            Ok(s) => Err(TaskError::Transient(format!("the webhook answered {s}"))),
            Err(e) => Err(TaskError::Transient(e)),
        }
    }
}

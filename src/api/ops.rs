//! Operations: liveness, readiness and Prometheus metrics.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::AppState;
use crate::store::tasks;

#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    pub status: String,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ModelReadiness {
    pub name: String,
    pub task: String,
    pub loaded: bool,
    pub error: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Readiness {
    /// `ready` or `not_ready`.
    pub status: String,
    pub database: String,
    /// The ONNX Runtime build, or why it is not loaded.
    pub onnxruntime: String,
    /// Where the models run: `cpu` or `cuda` (`detection.execution_provider`; a CUDA provider
    /// that is not there falls back to the CPU).
    pub execution_provider: String,
    /// Why the models run on the CPU although another provider was configured.
    pub execution_provider_fallback: Option<String>,
    pub models: Vec<ModelReadiness>,
}

/// Liveness
///
/// The process answers.
#[utoipa::path(get, path = "/healthz", tag = "ops",
    responses((status = 200, description = "The process is alive", body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".into(),
    })
}

/// Readiness
///
/// The database answers and the models loaded; 503 otherwise, with the reason.
#[utoipa::path(get, path = "/readyz", tag = "ops",
    responses(
        (status = 200, description = "Database and models are ready", body = Readiness),
        (status = 503, description = "Not ready; the body says what is missing", body = Readiness),
    ))]
pub async fn readyz(State(state): State<AppState>) -> (StatusCode, Json<Readiness>) {
    let database = match state.app.db.ping().await {
        Ok(_) => "ok".to_string(),
        Err(e) => format!("error: {e}"),
    };
    let runtime = &state.runtime;
    let ready = database == "ok" && runtime.ready() && !state.is_shutting_down();
    let body = Readiness {
        status: if ready { "ready" } else { "not_ready" }.into(),
        database,
        onnxruntime: match &runtime.onnxruntime {
            Ok(info) => info.clone(),
            Err(e) => format!("error: {e}"),
        },
        execution_provider: runtime.execution_provider.running.name().into(),
        execution_provider_fallback: runtime.execution_provider.fallback.clone(),
        models: runtime
            .models
            .iter()
            .map(|m| ModelReadiness {
                name: m.name.clone(),
                task: m.task.clone(),
                loaded: m.loaded,
                error: m.error.clone(),
            })
            .collect(),
    };
    let status = if ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (status, Json(body))
}

/// Prometheus metrics
///
/// Requests, tasks and their durations, in the Prometheus text format.
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
pub async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    let mut depth = std::collections::HashMap::new();
    if let Ok(rows) = tasks::depth(&state.app.db).await {
        for (kind, status, n) in rows {
            depth.insert((kind, status), n);
        }
    }
    for kind in state.task_kinds.iter() {
        for status in [tasks::ENQUEUED, tasks::PROCESSING] {
            let n = depth
                .get(&(kind.to_string(), status.to_string()))
                .copied()
                .unwrap_or(0);
            metrics::gauge!("trestle_queue_depth", "kind" => *kind, "status" => status)
                .set(n as f64);
        }
    }
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics.render(),
    )
}

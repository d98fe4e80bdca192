//! HTTP only: routers per resource, extractors, DTOs and middleware; the OpenAPI document's
//! header and finishing touches are `openapi.rs`.

pub mod assets;
pub mod auth;
pub mod chains;
pub mod detections;
pub mod dto;
pub mod etag;
pub mod events;
pub mod extract;
pub mod files;
pub mod idempotency;
pub mod images;
pub mod keys;
pub mod models;
mod openapi;
pub mod ops;
pub mod pictures;
pub mod request_id;
pub mod surveys;
pub mod tasks;
pub mod ui;
pub mod uploads;
pub mod webhooks;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::{from_fn, from_fn_with_state, Next};
use axum::response::{IntoResponse, Response};
use axum::Router;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use utoipa::openapi::OpenApi as OpenApiDoc;
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;
use utoipa_swagger_ui::SwaggerUi;

use crate::error::{ApiError, ErrorCode};
use crate::jobs::App;
use trestle_vision::runtime::RuntimeStatus;

#[derive(Clone)]
pub struct AppState {
    pub app: App,
    pub runtime: Arc<RuntimeStatus>,
    pub metrics: PrometheusHandle,
    pub limiter: Arc<auth::RateLimiter>,
    pub task_kinds: Arc<Vec<&'static str>>,
    pub shutting_down: Arc<AtomicBool>,
    /// The work a client waits on (checking uploaded photos, drawing pictures) has its own
    /// small pool, so a request is not queued behind the background tasks (detection,
    /// indexing, matching) that hold the queue's.
    pub requests: crate::jobs::CpuPool,
    /// Which request writes which resumable upload now.
    pub upload_writers: uploads::Writers,
}

impl AppState {
    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::Relaxed)
    }
}

/// One Prometheus recorder per process.
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let buckets = [
                0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
                300.0,
            ];
            let builder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &buckets)
                .expect("buckets are not empty");
            let recorder = builder.build_recorder();
            let handle = recorder.handle();
            // Another recorder may already be installed (tests): keep ours readable either way.
            let _ = metrics::set_global_recorder(recorder);
            handle
        })
        .clone()
}

/// The v1 routes and their OpenAPI document.
pub fn api_router() -> (Router<AppState>, OpenApiDoc) {
    let parts = OpenApiRouter::with_openapi(openapi::ApiDoc::openapi())
        .routes(routes!(assets::create_asset, assets::list_assets))
        .routes(routes!(
            assets::get_asset,
            assets::update_asset,
            assets::delete_asset
        ))
        .routes(routes!(assets::asset_progress))
        .routes(routes!(surveys::create_survey, surveys::list_surveys))
        .routes(routes!(surveys::get_survey, surveys::delete_survey))
        .routes(routes!(images::upload_images, images::list_images))
        .routes(routes!(images::get_image, images::delete_image))
        .routes(routes!(files::get_image_file))
        .routes(routes!(files::get_image_thumbnail))
        .routes(routes!(detections::import_survey_detections))
        .routes(routes!(
            detections::put_image_detections,
            detections::list_image_detections
        ))
        .routes(routes!(chains::list_chains))
        .routes(routes!(chains::get_chain))
        .routes(routes!(chains::list_overlaps))
        .routes(routes!(chains::list_matches))
        .routes(routes!(chains::export_asset))
        .routes(routes!(pictures::image_overlay_png))
        .routes(routes!(pictures::image_overlay_jpg))
        .routes(routes!(pictures::chain_view))
        .routes(routes!(pictures::chain_thumbnail))
        .routes(routes!(pictures::overlap_view))
        .routes(routes!(events::stream_events))
        .routes(routes!(webhooks::create_webhook, webhooks::list_webhooks))
        .routes(routes!(webhooks::delete_webhook))
        .routes(routes!(webhooks::list_deliveries))
        .routes(routes!(tasks::list_tasks))
        .routes(routes!(tasks::get_task))
        .routes(routes!(tasks::cancel_task))
        .routes(routes!(keys::create_key, keys::list_keys))
        .routes(routes!(keys::delete_key))
        .routes(routes!(models::list_models))
        .routes(routes!(ops::healthz))
        .routes(routes!(ops::readyz))
        .routes(routes!(ops::metrics))
        .split_for_parts();
    // The routes join the document after ApiDoc's modifiers ran: finish it now.
    let (router, mut doc) = parts;
    openapi::finish(&mut doc);
    // The tus protocol's routes: a protocol of headers for tus clients, told in docs/api.md
    // and left out of the document (schemathesis would call its methods undeclared).
    let tus = Router::new()
        .route(
            "/v1/surveys/{survey_id}/uploads",
            axum::routing::post(uploads::create).options(uploads::options),
        )
        .route(
            "/v1/uploads/{upload_id}",
            axum::routing::get(uploads::get_upload)
                .patch(uploads::patch)
                .head(uploads::head)
                .delete(uploads::terminate)
                .options(uploads::options),
        );
    (router.merge(tus), doc)
}

pub fn openapi() -> OpenApiDoc {
    api_router().1
}

pub fn router(state: AppState) -> Router {
    let (api, doc) = api_router();
    let router = api
        .merge(SwaggerUi::new("/docs").url("/openapi.json", doc))
        .merge(ui::router())
        .fallback(|| async { ApiError::new(ErrorCode::RouteNotFound, "no such route") })
        .layer(DefaultBodyLimit::disable())
        .layer(from_fn_with_state(state.clone(), idempotency::layer))
        .layer(from_fn_with_state(state.clone(), deadline))
        .layer(from_fn_with_state(state.clone(), refuse_oversized))
        .layer(tower_http::catch_panic::CatchPanicLayer::new())
        .layer(from_fn(normalize_errors))
        .layer(from_fn(record_metrics))
        .layer(from_fn(request_id::layer));
    // Outermost: a preflight is answered before anything else looks at it.
    match cors_layer(&state.app.config.cors) {
        Ok(Some(cors)) => router.layer(cors),
        _ => router,
    }
    .with_state(state)
}

/// A worker process answers its health, readiness and metrics, and nothing else.
pub fn worker_router(state: AppState) -> Router {
    let (api, _) = OpenApiRouter::<AppState>::new()
        .routes(routes!(ops::healthz))
        .routes(routes!(ops::readyz))
        .routes(routes!(ops::metrics))
        .split_for_parts();
    api.fallback(|| async {
        ApiError::new(
            ErrorCode::RouteNotFound,
            "a worker process serves /healthz, /readyz and /metrics only",
        )
    })
    .layer(from_fn(normalize_errors))
    .layer(from_fn(record_metrics))
    .with_state(state)
}

/// Headers a browser page on an allowed origin may send, and read from the answers.
const CORS_REQUEST_HEADERS: [&str; 14] = [
    "authorization",
    "content-type",
    "if-none-match",
    "if-match",
    idempotency::HEADER,
    request_id::HEADER,
    "last-event-id",
    "tus-resumable",
    "upload-length",
    "upload-offset",
    "upload-metadata",
    "upload-checksum",
    "upload-defer-length",
    "x-http-method-override",
];
const CORS_EXPOSED_HEADERS: [&str; 15] = [
    "etag",
    "retry-after",
    "content-disposition",
    request_id::HEADER,
    idempotency::REPLAYED,
    "link",
    "location",
    "tus-resumable",
    "tus-version",
    "tus-extension",
    "tus-checksum-algorithm",
    "upload-offset",
    "upload-length",
    "upload-expires",
    uploads::IMAGE_ID,
];

/// CORS for the configured origins (`cors.allowed_origins`); none configured, none at all. An
/// origin that is not a valid header value is refused with its name.
pub fn cors_layer(
    cfg: &crate::config::CorsConfig,
) -> Result<Option<tower_http::cors::CorsLayer>, String> {
    use tower_http::cors::{AllowOrigin, CorsLayer};
    if cfg.allowed_origins.is_empty() {
        return Ok(None);
    }
    let origin = if cfg.allowed_origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        let mut list = Vec::new();
        for o in &cfg.allowed_origins {
            let trimmed = o.trim_end_matches('/');
            if !(trimmed.starts_with("http://") || trimmed.starts_with("https://")) {
                return Err(format!(
                    "cors.allowed_origins: `{o}` is not an origin (scheme://host[:port]) or `*`"
                ));
            }
            list.push(
                header::HeaderValue::from_str(trimmed)
                    .map_err(|_| format!("cors.allowed_origins: `{o}` is not a valid origin"))?,
            );
        }
        AllowOrigin::list(list)
    };
    Ok(Some(
        CorsLayer::new()
            .allow_origin(origin)
            .allow_methods([
                Method::GET,
                Method::HEAD,
                Method::POST,
                Method::PUT,
                Method::PATCH,
                Method::DELETE,
            ])
            .allow_headers(CORS_REQUEST_HEADERS.map(header::HeaderName::from_static))
            .expose_headers(CORS_EXPOSED_HEADERS.map(header::HeaderName::from_static))
            .max_age(Duration::from_secs(cfg.max_age_secs)),
    ))
}

/// A photo's bytes: a multipart upload, or a resumable upload's next bytes (tus `PATCH`).
fn is_upload(request: &Request) -> bool {
    let path = request.uri().path();
    (request.method() == Method::POST && path.ends_with("/images"))
        || (request.method() == Method::PATCH && path.starts_with("/v1/uploads/"))
}

/// A detection import: a COCO file for a survey, or one photo's detections.
fn is_import(request: &Request) -> bool {
    matches!(*request.method(), Method::POST | Method::PUT)
        && request.uri().path().ends_with("/detections")
}

/// The most bytes a request's body may hold (`limits` in the configuration): an upload of
/// photos `max_request_bytes`, a detection import `max_import_bytes`, any other JSON body
/// 2 MiB.
fn body_limit(limits: &crate::config::Limits, request: &Request, upload: bool) -> u64 {
    if upload {
        limits.max_request_bytes
    } else if is_import(request) {
        limits.max_import_bytes
    } else {
        JSON_BODY_LIMIT
    }
}

/// Refuses a declared body over its limit before a byte of it is read. A body that declares
/// no length (chunked) is cut at the limit while it is read: a JSON body then gets the same
/// 413, and an upload's own checks bound every file of it.
async fn refuse_oversized(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let upload = is_upload(&request);
    let limit = body_limit(&state.app.config.limits, &request, upload);
    let declared = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit) {
        return ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!("the body is over the limit of {limit} bytes"),
        )
        .into_response();
    }
    if upload {
        return next.run(request).await;
    }
    let request = request.map(|body| {
        axum::body::Body::new(http_body_util::Limited::new(
            body,
            usize::try_from(limit).unwrap_or(usize::MAX),
        ))
    });
    next.run(request).await
}

/// JSON bodies other than detection imports are small: 2 MiB.
const JSON_BODY_LIMIT: u64 = 2 << 20;

/// Every request has a deadline; uploads have their own, longer one.
async fn deadline(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let limits = &state.app.config.limits;
    let secs = if is_upload(&request) {
        limits.upload_timeout_secs
    } else {
        limits.request_timeout_secs
    };
    match tokio::time::timeout(Duration::from_secs(secs), next.run(request)).await {
        Ok(response) => response,
        Err(_) => ApiError::new(
            ErrorCode::RequestTimeout,
            format!("the request took longer than {secs} s"),
        )
        .into_response(),
    }
}

/// Responses made outside the handlers (no route, wrong method, a panic) speak the error table too.
async fn normalize_errors(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) {
        return response;
    }
    let is_json = response
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if is_json {
        return response;
    }
    let code = match status {
        StatusCode::NOT_FOUND => ErrorCode::RouteNotFound,
        StatusCode::METHOD_NOT_ALLOWED => ErrorCode::MethodNotAllowed,
        StatusCode::PAYLOAD_TOO_LARGE => ErrorCode::PayloadTooLarge,
        StatusCode::REQUEST_TIMEOUT => ErrorCode::RequestTimeout,
        StatusCode::UNSUPPORTED_MEDIA_TYPE => ErrorCode::UnsupportedMediaType,
        s if s.is_client_error() => ErrorCode::BadRequest,
        _ => ErrorCode::Internal,
    };
    let message = match code {
        ErrorCode::MethodNotAllowed => "this route does not accept that method".to_string(),
        ErrorCode::Internal => "an internal error occurred".to_string(),
        _ => status.canonical_reason().unwrap_or("error").to_lowercase(),
    };
    let mut fixed = ApiError::new(code, message).into_response();
    if let Some(allow) = response.headers().get(header::ALLOW) {
        fixed.headers_mut().insert(header::ALLOW, allow.clone());
    }
    fixed
}

async fn record_metrics(request: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = request.method().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let response = next.run(request).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!("trestle_http_requests_total", "method" => method.clone(), "route" => route.clone(), "status" => status)
        .increment(1);
    metrics::histogram!("trestle_http_request_duration_seconds", "method" => method, "route" => route)
        .record(started.elapsed().as_secs_f64());
    response
}

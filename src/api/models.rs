//! `GET /v1/models`: the models the service loaded, their classes and versions, and which
//! defect classes have no model (their detections can only be imported).

use axum::extract::State;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::auth::{scope, Authorized};
use super::AppState;
use crate::error::ApiResult;

#[derive(Debug, Serialize, ToSchema)]
pub struct ModelInfo {
    pub name: String,
    /// `semantic` (detection) or `descriptor` (retrieval).
    pub task: String,
    /// Recorded on every detection the model makes, as `name@version`.
    pub version: Option<String>,
    /// Output classes in order.
    pub classes: Vec<String>,
    /// Classes it reports as detections, with their probability thresholds.
    pub detects: Vec<DetectedClass>,
    /// Tile side, pixels (detection models).
    pub tile: Option<u32>,
    pub loaded: bool,
    pub error: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct DetectedClass {
    pub class: String,
    pub threshold: f32,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ClassCoverage {
    pub class: String,
    /// The loaded model that detects it, `name@version`; null when none does.
    pub model: Option<String>,
    /// Why there is none, when there is none.
    pub note: Option<String>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ModelList {
    pub items: Vec<ModelInfo>,
    /// Every class of the COCO contract (crack, corrosion, ruler) and any other a model reports.
    pub classes: Vec<ClassCoverage>,
}

/// List the detection models
///
/// Each model of `models/models.toml`, whether it loaded, and which classes a model covers.
#[utoipa::path(get, path = "/v1/models", tag = "ops",
    responses((status = 200, body = ModelList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_models(
    State(state): State<AppState>,
    Authorized(_caller, _): Authorized<scope::AssetsRead>,
) -> ApiResult<Json<ModelList>> {
    let runtime = &state.runtime;
    let items = runtime
        .models
        .iter()
        .map(|m| {
            let segmenter = runtime.segmenters.iter().find(|s| s.name == m.name);
            ModelInfo {
                name: m.name.clone(),
                task: m.task.clone(),
                version: m.version.clone(),
                classes: m.classes.clone(),
                detects: segmenter
                    .map(|s| {
                        s.reported
                            .iter()
                            .map(|r| DetectedClass {
                                class: r.class.clone(),
                                threshold: r.threshold,
                            })
                            .collect()
                    })
                    .unwrap_or_default(),
                tile: segmenter.map(|s| s.tile),
                loaded: m.loaded,
                error: m.error.clone(),
            }
        })
        .collect();
    let known: Vec<String> = trestle_core::coco::truth_categories()
        .into_iter()
        .map(|c| c.name)
        .collect();
    let known: Vec<&str> = known.iter().map(String::as_str).collect();
    let classes = trestle_vision::detect::coverage(&known, &runtime.segmenters)
        .into_iter()
        .map(|(class, model)| ClassCoverage {
            class: class.to_string(),
            note: model.is_none().then(|| {
                "no bundled model: import its detections (detection: external)".to_string()
            }),
            model: model.map(|s| format!("{}@{}", s.name, s.version)),
        })
        .collect();
    Ok(Json(ModelList { items, classes }))
}

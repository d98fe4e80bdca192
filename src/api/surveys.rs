//! `/v1/assets/{asset_id}/surveys` and `/v1/surveys/{survey_id}`: inspections of an asset.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use axum::Json;
use chrono::{DateTime, NaiveDate, Utc};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::assets::visible;
use super::auth::{scope, Authorized, Caller};
use super::dto::{list_type, paged, text, ts, PageQuery, TaskSummary};
use super::extract::{ApiJson, ApiPath, ApiQuery};
use super::AppState;
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::jobs::purge;
use crate::store::{surveys, tasks, StoreError};

#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// A drone flight.
    Uav,
    /// Hand-held photos.
    Manual,
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
#[schema(as = SurveyDetection)]
pub enum Detection {
    /// The bundled models detect defects.
    #[default]
    Model,
    /// Detections are imported (COCO) instead.
    External,
}

impl Source {
    fn as_str(self) -> &'static str {
        match self {
            Source::Uav => "uav",
            Source::Manual => "manual",
        }
    }
}

impl Detection {
    fn as_str(self) -> &'static str {
        match self {
            Detection::Model => "model",
            Detection::External => "external",
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Survey {
    pub id: i64,
    pub asset_id: i64,
    pub name: String,
    /// The inspection's date, `YYYY-MM-DD`.
    pub captured_on: NaiveDate,
    pub source: Source,
    pub detection: Detection,
    pub image_count: i64,
    pub created_at: DateTime<Utc>,
}

impl From<surveys::Survey> for Survey {
    fn from(s: surveys::Survey) -> Self {
        Self {
            id: s.id,
            asset_id: s.asset_id,
            name: s.name,
            captured_on: NaiveDate::parse_from_str(&s.captured_on, "%Y-%m-%d").unwrap_or_default(),
            source: if s.source == "manual" {
                Source::Manual
            } else {
                Source::Uav
            },
            detection: if s.detection == "external" {
                Detection::External
            } else {
                Detection::Model
            },
            image_count: s.image_count,
            created_at: ts(s.created_at),
        }
    }
}

list_type!(SurveyList, Survey);

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"name": "Spring flight 2025", "captured_on": "2025-05-01", "source": "uav", "detection": "model"}))]
pub struct CreateSurvey {
    #[schema(
        pattern = r"^[^\x00-\x08\x0b-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x08\x0b-\x1f\x7f-\x9f]*$",
        max_length = 200
    )]
    pub name: String,
    /// `YYYY-MM-DD`.
    pub captured_on: NaiveDate,
    pub source: Source,
    #[serde(default)]
    pub detection: Detection,
}

fn not_found(id: i64) -> ApiError {
    ApiError::new(
        ErrorCode::SurveyNotFound,
        format!("survey {id} does not exist"),
    )
}

/// The survey, if it exists and the caller may see its asset.
pub async fn visible_survey(
    state: &AppState,
    caller: &Caller,
    id: i64,
) -> ApiResult<surveys::Survey> {
    let survey = surveys::get(&state.app.db, id)
        .await?
        .ok_or_else(|| not_found(id))?;
    caller.check_asset(survey.asset_id, not_found(id))?;
    Ok(survey)
}

/// Create a survey
///
/// One inspection of the asset: a date, a source (`uav` or `manual`) and where detections come from (`model` or `external`).
#[utoipa::path(post, path = "/v1/assets/{asset_id}/surveys", tag = "surveys", request_body = CreateSurvey,
    params(("asset_id" = i64, Path, description = "Asset id")),
    responses((status = 201, body = Survey)),
    security(("api_key" = ["assets.write"])))]
pub async fn create_survey(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(asset_id): ApiPath<i64>,
    ApiJson(body): ApiJson<CreateSurvey>,
) -> ApiResult<(StatusCode, Json<Survey>)> {
    visible(&state, &caller, asset_id).await?;
    let name = text("name", &body.name, 200)?;
    let captured_on = body.captured_on.format("%Y-%m-%d").to_string();
    let mut tx = state.app.db.write().await?;
    let survey = surveys::create(
        &mut tx,
        &surveys::NewSurvey {
            asset_id,
            name: &name,
            captured_on: &captured_on,
            source: body.source.as_str(),
            detection: body.detection.as_str(),
        },
    )
    .await
    .map_err(|e| match &e {
        StoreError::NotFound(_) => ApiError::new(
            ErrorCode::AssetNotFound,
            format!("asset {asset_id} does not exist"),
        ),
        _ => e.into(),
    })?;
    tx.commit().await?;
    Ok((StatusCode::CREATED, Json(survey.into())))
}

/// List an asset's surveys
///
/// By capture date, with their photo counts.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/surveys", tag = "surveys",
    params(("asset_id" = i64, Path, description = "Asset id"), PageQuery),
    responses((status = 200, body = SurveyList, headers(("Link" = String, description = "`<url>; rel=\"next\"`: the next page by cursor, when this page is full")))),
    security(("api_key" = ["assets.read"])))]
pub async fn list_surveys(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(asset_id): ApiPath<i64>,
    ApiQuery(query): ApiQuery<PageQuery>,
) -> ApiResult<Response> {
    let page = query.page()?;
    visible(&state, &caller, asset_id).await?;
    // The cursor is a place in (capture date, id) order: a survey of this asset.
    if let Some(after) = page.after {
        let known = surveys::get(&state.app.db, after).await?;
        if known.is_none_or(|s| s.asset_id != asset_id) {
            return Err(ApiError::new(
                ErrorCode::InvalidParameter,
                format!("`after` names no survey of asset {asset_id}"),
            ));
        }
    }
    let (rows, total) = surveys::list(&state.app.db, asset_id, page).await?;
    let (count, last) = (rows.len(), rows.last().map(|s| s.id));
    let list = SurveyList::new(rows.into_iter().map(Into::into).collect(), total, page);
    let path = format!("/v1/assets/{asset_id}/surveys");
    Ok(paged(list, &path, page, count, last, &[]))
}

/// Get a survey
///
/// Its date, source, detection mode and photo count.
#[utoipa::path(get, path = "/v1/surveys/{survey_id}", tag = "surveys",
    params(("survey_id" = i64, Path, description = "Survey id")),
    responses((status = 200, body = Survey)),
    security(("api_key" = ["assets.read"])))]
pub async fn get_survey(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Survey>> {
    Ok(Json(visible_survey(&state, &caller, id).await?.into()))
}

/// Delete a survey
///
/// Its photos and detections go at once; a `purge` task removes the files, and the asset's chains are rebuilt.
#[utoipa::path(delete, path = "/v1/surveys/{survey_id}", tag = "surveys",
    params(("survey_id" = i64, Path, description = "Survey id")),
    responses((status = 202, description = "Deleted with its images; the task removes their files", body = TaskSummary)),
    security(("api_key" = ["assets.write"])))]
pub async fn delete_survey(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsWrite>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<(StatusCode, Json<TaskSummary>)> {
    visible_survey(&state, &caller, id).await?;
    let task = purge::delete(&state.app, tasks::Owner::Survey(id))
        .await?
        .ok_or_else(|| not_found(id))?;
    Ok((StatusCode::ACCEPTED, Json((&task).into())))
}

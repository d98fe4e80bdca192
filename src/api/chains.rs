//! Results of an asset: chains (one physical defect each), matched photo pairs, defect
//! matches, and the COCO export with defect ids.

use axum::extract::State;
use axum::Json;
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::assets::visible;
use super::auth::{scope, Authorized};
use super::detections::{to_dto, Detection};
use super::dto::{list_type, ts, PageQuery};
use super::extract::{ApiPath, ApiQuery};
use super::AppState;
use crate::defects::{self, AssetDefects, Defect};
use crate::error::{ApiError, ApiResult, ErrorCode};
use crate::store::{chains, matches};
use trestle_core::coco::CocoFile;

#[derive(Debug, Serialize, ToSchema)]
pub struct Occurrence {
    pub image_id: i64,
    pub file_name: String,
    pub survey_id: i64,
    pub captured_on: String,
    pub detection: Detection,
}

pub use crate::defects::SurveySize;

#[derive(Debug, Serialize, ToSchema)]
pub struct Chain {
    pub id: i64,
    pub asset_id: i64,
    pub class: String,
    /// Occurrences: detections of this one defect, in as many photos.
    pub size: usize,
    pub images: usize,
    pub survey_ids: Vec<i64>,
    pub first_seen: String,
    pub last_seen: String,
    /// The largest occurrence.
    pub representative: Option<Occurrence>,
    /// How the defect's size changed from survey to survey.
    pub growth: Vec<SurveySize>,
    pub created_at: DateTime<Utc>,
    pub updated_at: DateTime<Utc>,
    /// Only in `GET /v1/chains/{id}`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub occurrences: Option<Vec<Occurrence>>,
}

list_type!(ChainList, Chain);

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ChainQuery {
    pub class: Option<String>,
    /// Only chains with an occurrence in this survey.
    pub survey: Option<i64>,
    /// Only chains with at least this many occurrences.
    pub min_size: Option<usize>,
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    #[param(minimum = 0, maximum = 2147483647)]
    pub offset: Option<i64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Overlap {
    pub image_a: i64,
    pub image_b: i64,
    pub s_sift: Option<f64>,
    pub s_cnn: Option<f64>,
    pub s: Option<f64>,
    pub tentative: i64,
    pub inliers: i64,
    /// `homography` or `fundamental`.
    pub model: Option<String>,
    pub verified: bool,
}

list_type!(OverlapList, Overlap);

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct OverlapQuery {
    /// Only verified pairs (default false: every pair that was matched).
    pub verified: Option<bool>,
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    #[param(minimum = 0, maximum = 2147483647)]
    pub offset: Option<i64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct DefectMatch {
    pub detection_a: i64,
    pub detection_b: i64,
    pub image_a: i64,
    pub image_b: i64,
    /// Verified keypoint matches that fall on both detections. Fewer than
    /// `matching.verify.min_votes` (even none) where the match stands on its masks'
    /// agreement alone (`matching.verify.agreement_alone`).
    pub votes: i64,
    /// Under a homography: the share of one mask that lands on the other.
    pub agreement: Option<f64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct DefectMatchList {
    pub items: Vec<DefectMatch>,
    pub total: i64,
}

fn occurrence(o: defects::Occurrence<'_>, chain_id: i64) -> Occurrence {
    Occurrence {
        image_id: o.image.id,
        file_name: o.image.file_name.clone(),
        survey_id: o.survey.id,
        captured_on: o.survey.captured_on.clone(),
        detection: to_dto(o.detection.clone(), Some(chain_id)),
    }
}

fn chain_dto(d: Defect<'_>, with_occurrences: bool) -> Chain {
    let id = d.chain.id;
    Chain {
        id,
        asset_id: d.chain.asset_id,
        class: d.chain.class.clone(),
        size: d.occurrences.len(),
        images: d.images,
        survey_ids: d.survey_ids(),
        first_seen: d.first_seen().unwrap_or_default().to_string(),
        last_seen: d.last_seen().unwrap_or_default().to_string(),
        representative: d.representative().map(|o| occurrence(o, id)),
        created_at: ts(d.chain.created_at),
        updated_at: ts(d.chain.updated_at),
        occurrences: with_occurrences
            .then(|| d.occurrences.iter().map(|o| occurrence(*o, id)).collect()),
        growth: d.growth,
    }
}

/// List an asset's defects
///
/// Each physical defect once (a chain of its occurrences across photos and surveys), largest first, with its largest occurrence and its growth per survey.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/chains", tag = "chains",
    params(("asset_id" = i64, Path, description = "Asset id"), ChainQuery),
    responses((status = 200, description = "The asset's defects, each once, largest first", body = ChainList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_chains(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(asset_id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<ChainQuery>,
) -> ApiResult<Json<ChainList>> {
    let page = PageQuery {
        limit: q.limit,
        offset: q.offset,
        after: None,
    }
    .page()?;
    visible(&state, &caller, asset_id).await?;
    let defects = AssetDefects::load(&state.app.db, asset_id).await?;
    let mut all: Vec<Chain> = defects
        .chains()
        .iter()
        .map(|c| chain_dto(defects.describe(c), false))
        .filter(|c| q.class.as_deref().is_none_or(|k| c.class == k))
        .filter(|c| q.survey.is_none_or(|s| c.survey_ids.contains(&s)))
        .filter(|c| q.min_size.is_none_or(|m| c.size >= m))
        .collect();
    all.sort_by(|a, b| b.size.cmp(&a.size).then(a.id.cmp(&b.id)));
    let total = all.len() as i64;
    let items = all
        .into_iter()
        .skip(page.offset as usize)
        .take(page.limit as usize)
        .collect();
    Ok(Json(ChainList::new(items, total, page)))
}

/// Get one defect
///
/// A chain with every occurrence: the photo, the survey date and the detection, oldest survey first.
#[utoipa::path(get, path = "/v1/chains/{chain_id}", tag = "chains",
    params(("chain_id" = i64, Path, description = "Chain id")),
    responses((status = 200, description = "One defect with every photo it appears in", body = Chain)),
    security(("api_key" = ["assets.read"])))]
pub async fn get_chain(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(id): ApiPath<i64>,
) -> ApiResult<Json<Chain>> {
    let chain = visible_chain(&state, &caller, id).await?;
    let defects = AssetDefects::load(&state.app.db, chain.asset_id).await?;
    Ok(Json(chain_dto(defects.describe(&chain), true)))
}

pub(super) fn chain_not_found(id: i64) -> ApiError {
    ApiError::new(
        ErrorCode::ChainNotFound,
        format!("chain {id} does not exist"),
    )
}

/// The chain, if the caller's key may see its asset (else 404, as if it did not exist).
pub(super) async fn visible_chain(
    state: &AppState,
    caller: &super::auth::Caller,
    id: i64,
) -> ApiResult<chains::Chain> {
    let chain = chains::get(&state.app.db, id)
        .await?
        .ok_or_else(|| chain_not_found(id))?;
    caller.check_asset(chain.asset_id, chain_not_found(id))?;
    Ok(chain)
}

/// List matched photo pairs
///
/// The photo pairs matching tried, with their retrieval scores, inliers and whether a homography or fundamental matrix verified them.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/overlaps", tag = "chains",
    params(("asset_id" = i64, Path, description = "Asset id"), OverlapQuery),
    responses((status = 200, description = "Photo pairs that were matched, with their scores", body = OverlapList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_overlaps(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(asset_id): ApiPath<i64>,
    ApiQuery(q): ApiQuery<OverlapQuery>,
) -> ApiResult<Json<OverlapList>> {
    let page = PageQuery {
        limit: q.limit,
        offset: q.offset,
        after: None,
    }
    .page()?;
    visible(&state, &caller, asset_id).await?;
    let verified = q.verified.unwrap_or(false);
    let rows = matches::overlaps(&state.app.db, asset_id, verified, page).await?;
    let total = matches::count_overlaps(&state.app.db, asset_id, verified).await?;
    let items = rows
        .into_iter()
        .map(|o| Overlap {
            image_a: o.image_a,
            image_b: o.image_b,
            s_sift: o.s_sift,
            s_cnn: o.s_cnn,
            s: o.s,
            tentative: o.tentative,
            inliers: o.inliers,
            model: o.model,
            verified: o.verified,
        })
        .collect();
    Ok(Json(OverlapList::new(items, total, page)))
}

/// List defect matches
///
/// The detection pairs judged the same defect, with their votes and mask agreement: the edges the chains are made of.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/matches", tag = "chains",
    params(("asset_id" = i64, Path, description = "Asset id")),
    responses((status = 200, description = "Defect matches: detection pairs judged the same defect", body = DefectMatchList)),
    security(("api_key" = ["assets.read"])))]
pub async fn list_matches(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(asset_id): ApiPath<i64>,
) -> ApiResult<Json<DefectMatchList>> {
    visible(&state, &caller, asset_id).await?;
    let items: Vec<DefectMatch> = matches::defect_matches(&state.app.db, asset_id)
        .await?
        .into_iter()
        .map(|m| DefectMatch {
            detection_a: m.detection_a,
            detection_b: m.detection_b,
            image_a: m.image_a,
            image_b: m.image_b,
            votes: m.votes,
            agreement: m.agreement,
        })
        .collect();
    Ok(Json(DefectMatchList {
        total: items.len() as i64,
        items,
    }))
}

/// Export an asset as COCO
///
/// Every photo and detection, `defect_id` the chain, with the defect matches and verified overlaps: the same shape as a truth file, for `trestle eval`.
#[utoipa::path(get, path = "/v1/assets/{asset_id}/export", tag = "chains",
    params(("asset_id" = i64, Path, description = "Asset id")),
    responses((status = 200, description = "COCO with defect_id = chain, defect_matches and verified overlaps: the truth format", body = CocoFile)),
    security(("api_key" = ["assets.read"])))]
pub async fn export_asset(
    State(state): State<AppState>,
    Authorized(caller, _): Authorized<scope::AssetsRead>,
    ApiPath(asset_id): ApiPath<i64>,
) -> ApiResult<Json<CocoFile>> {
    visible(&state, &caller, asset_id).await?;
    Ok(Json(crate::export::asset(&state.app.db, asset_id).await?))
}

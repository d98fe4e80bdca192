//! `close_graph`: plans what is still to match in an asset. It closes the overlap graph: pairs
//! whose photos share a verified partner, were never matched, and are predicted to overlap are
//! queued for matching (`match_pairs`), whose results bring the asset back here, until none is
//! left; it has retrieval reach further for the photos that verified no pair at all; and it
//! has failed pairs matched again once predicted (see `pending_pairs` and `last_tries`). Runs
//! one at a time per asset.

use std::collections::{BTreeMap, HashMap, HashSet};

use async_trait::async_trait;

use super::retrieval::{further, zoom_surveys, Scorer};
use super::{TaskContext, TaskError, TaskHandler, TaskKind, NOT_DEFECTS};
use crate::config::MatchingConfig;
use crate::overlaps::closure::{self, Closure, Edge};
use crate::store::matches::Known;
use crate::store::tasks::{self, Task};
use crate::store::{detections, images, matches, surveys, Conn, StoreError, Tx};

pub struct CloseGraph;

#[async_trait]
impl TaskHandler for CloseGraph {
    fn kind(&self) -> TaskKind {
        TaskKind::CloseGraph
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        let asset_id = task
            .asset_id
            .ok_or_else(|| TaskError::Input("close_graph task without an asset".into()))?;
        // Planning runs in a read transaction: one snapshot of the asset, without SQLite's
        // write lock. It is CPU work (retrieval scores, shapes, the closure): holding the
        // write lock through it made every other writer wait, and on a loaded machine past the
        // busy timeout, so heartbeats, claims and uploads failed with "database is locked"
        // (issue 24). It runs one at a time per asset; a match that commits meanwhile enqueues
        // the next one, which sees it.
        let mut read = ctx.app.db.read().await?;
        crate::failpoint::hit(crate::failpoint::CLOSE_GRAPH_PLANNING)
            .map_err(|e| TaskError::Transient(e.to_string()))?;
        let cfg = &ctx.app.config.matching;
        let mut pending = pending_pairs(&mut read, asset_id, cfg).await?;
        let last = pending.is_empty();
        if last {
            pending = last_tries(&mut read, asset_id, cfg).await?;
        }
        read.rollback().await?;
        let mut by_photo: BTreeMap<i64, Vec<i64>> = BTreeMap::new();
        for (a, c) in pending {
            by_photo.entry(c).or_default().push(a);
        }
        let mut tx = ctx.begin().await?;
        for (image, others) in by_photo {
            let mut next = ctx.app.new_task(TaskKind::MatchPairs);
            next.asset_id = Some(asset_id);
            next.image_id = Some(image);
            next.payload = serde_json::json!({ "pairs": others, "last": last });
            tasks::enqueue_once(&mut tx, &next).await?;
        }
        ctx.succeed(tx, task).await
    }
}

/// The closure's rule, from the matching config.
pub fn closure_rule(cfg: &MatchingConfig) -> Closure {
    Closure {
        min_overlap: cfg.closure.transitive_min_overlap,
        common: cfg.closure.transitive_common,
        defects: cfg.closure.transitive_defects,
    }
}

/// Whether failed pairs are matched again once predicted: the closure predicts them, and a
/// prediction is used (guided, under geometric verification).
fn retries(cfg: &MatchingConfig) -> bool {
    cfg.closure.retry_predicted
        && cfg.closure.transitive
        && cfg.closure.guided
        && cfg.verify.geometric
}

/// The asset's verified pairs, with the homography (a to b) where one explained the pair.
pub async fn verified_edges(db: impl Conn<'_>, asset_id: i64) -> Result<Vec<Edge>, StoreError> {
    Ok(matches::verified_pairs(db, asset_id)
        .await?
        .into_iter()
        .map(|(a, b, h, inliers)| Edge {
            a,
            b,
            h: h.and_then(|h| serde_json::from_str(&h).ok()),
            inliers,
        })
        .collect())
}

/// The pairs still to match, within the asset's budget of matched pairs: those of the photos
/// that verified nothing (see `isolated_pairs`), then those the closure of the overlap graph
/// asks for (see `overlaps::closure`; with `matching.closure.transitive`); and, counted already, the
/// failed pairs it now predicts that were matched without a prediction.
pub async fn pending_pairs(
    tx: &mut Tx,
    asset_id: i64,
    cfg: &MatchingConfig,
) -> Result<Vec<(i64, i64)>, StoreError> {
    let edges = verified_edges(&mut *tx, asset_id).await?;
    // Pairs already asked for (queued, not matched yet) count as matched: asked again they would
    // be matched twice, and left out of the count the asset would go over its budget.
    let queued: HashSet<(i64, i64)> =
        tasks::queued_pairs(&mut *tx, asset_id, TaskKind::MatchPairs.as_str())
            .await?
            .into_iter()
            .map(|(a, b)| (a.min(b), a.max(b)))
            .collect();
    let matched: HashSet<(i64, i64)> = matches::matched_pairs(&mut *tx, asset_id)
        .await?
        .into_iter()
        .chain(queued.iter().copied())
        .collect();
    // Pairs that failed before anything predicted where they lie, once more where the closure
    // predicts them now: matched again, they are tried guided and described from the other's
    // view (each once: a pair the closure asks for is matched knowing where it lies).
    let retry: HashSet<(i64, i64)> = if retries(cfg) {
        matches::failures(&mut *tx, asset_id, Known::Nothing as i64)
            .await?
            .into_iter()
            .filter(|p| !queued.contains(p))
            .collect()
    } else {
        HashSet::new()
    };
    let photos = images::for_asset(&mut *tx, asset_id).await?;
    let (sizes, defects) = shapes(tx, asset_id, &photos, cfg).await?;
    let sources = surveys::sources(&mut *tx, asset_id).await?;
    let budget: usize = photos
        .iter()
        .map(|i| match sources.get(&i.survey_id).map(String::as_str) {
            Some("manual") => cfg.closure.max_pairs_per_hand_held_photo,
            _ => cfg.closure.max_pairs_per_photo,
        })
        .fold(0, usize::saturating_add);
    let waiting = photos.iter().filter(|i| i.matched_at.is_none()).count();
    // Photos that verified nothing come first: retrieval reaches further for them once the
    // asset is quiet, every photo matched and no match queued (until then a later photo or the
    // closure may still find them; and it is ranked a few times, not after every match).
    let quiet = cfg.retrieval.isolated_top_k > 0 && quiet(tx, asset_id, &photos).await?;
    let mut pairs = if quiet {
        isolated_pairs(tx, asset_id, &photos, &edges, &matched, cfg).await?
    } else {
        Vec::new()
    };
    let mut again = Vec::new();
    if cfg.closure.transitive {
        for pair in closure::candidates(
            &edges,
            &matched,
            &retry,
            &sizes,
            &defects,
            closure_rule(cfg),
        ) {
            if retry.contains(&pair) {
                again.push(pair);
            } else {
                pairs.push(pair);
            }
        }
    }
    // The closure tops the asset's matched pairs up to its budget (k per photo) and no
    // further, likeliest pairs first, leaving room for the candidates of each photo retrieval
    // has still to match (retrieval is not capped: a new photo always gets its candidates).
    // A pair matched again is counted already. The candidates by S_zoom are reserved only
    // where retrieval scores it (a drone-only asset would otherwise hold back zoom_top_k pairs
    // a waiting photo never takes).
    let zoom = if zoom_surveys(&sources, cfg).is_empty() {
        0
    } else {
        cfg.retrieval.zoom_top_k
    };
    let per_photo = cfg
        .retrieval
        .top_k
        .saturating_add(cfg.retrieval.sequence_neighbours.saturating_mul(2))
        .saturating_add(cfg.retrieval.gps_nearest)
        .saturating_add(zoom);
    let left = budget
        .saturating_sub(matched.len())
        .saturating_sub(waiting.saturating_mul(per_photo));
    pairs.truncate(left);
    pairs.extend(again);
    Ok(pairs)
}

/// The kinds that bring no new pair: a queued one leaves the asset quiet.
const PLANNING: &[&str] = &[TaskKind::Chains.as_str(), TaskKind::CloseGraph.as_str()];

/// Whether the asset is quiet: every photo matched, and no task of it queued but chains and
/// this one.
async fn quiet(tx: &mut Tx, asset_id: i64, photos: &[images::Image]) -> Result<bool, StoreError> {
    Ok(photos.iter().all(|i| i.matched_at.is_some())
        && tasks::unfinished_besides(&mut *tx, asset_id, PLANNING).await? == 0)
}

/// The photos' sizes, and their defects' boxes where the closure looks for them.
async fn shapes(
    tx: &mut Tx,
    asset_id: i64,
    photos: &[images::Image],
    cfg: &MatchingConfig,
) -> Result<Shapes, StoreError> {
    let sizes: HashMap<i64, (u32, u32)> = photos
        .iter()
        .map(|i| (i.id, images::oriented_size(i)))
        .collect();
    let mut defects: HashMap<i64, Vec<closure::Region>> = HashMap::new();
    if cfg.closure.transitive && cfg.closure.transitive_defects {
        for (image, class, bbox) in detections::boxes_for_asset(&mut *tx, asset_id).await? {
            if !NOT_DEFECTS.contains(&class.as_str()) {
                defects
                    .entry(image)
                    .or_default()
                    .push((class, bbox.map(|v| v as f64)));
            }
        }
    }
    Ok((sizes, defects))
}

type Shapes = (HashMap<i64, (u32, u32)>, HashMap<i64, Vec<closure::Region>>);

/// Once the asset is quiet (every photo matched, no task of it queued but chains and this) and nothing
/// else is pending: the pairs that failed under a prediction, matched a last time where the
/// closure predicts them worth it from everything verified since (the prediction they were
/// tried under was made from fewer pairs, sometimes a wrong one). Each pair once.
pub async fn last_tries(
    tx: &mut Tx,
    asset_id: i64,
    cfg: &MatchingConfig,
) -> Result<Vec<(i64, i64)>, StoreError> {
    if !(cfg.closure.last_tries && retries(cfg)) {
        return Ok(Vec::new());
    }
    let photos = images::for_asset(&mut *tx, asset_id).await?;
    if !quiet(tx, asset_id, &photos).await? {
        return Ok(Vec::new());
    }
    let failed: HashSet<(i64, i64)> =
        matches::failures(&mut *tx, asset_id, Known::Predicted as i64)
            .await?
            .into_iter()
            .collect();
    if failed.is_empty() {
        return Ok(Vec::new());
    }
    let edges = verified_edges(&mut *tx, asset_id).await?;
    let matched: HashSet<(i64, i64)> = matches::matched_pairs(&mut *tx, asset_id)
        .await?
        .into_iter()
        .collect();
    let (sizes, defects) = shapes(tx, asset_id, &photos, cfg).await?;
    Ok(closure::candidates(
        &edges,
        &matched,
        &failed,
        &sizes,
        &defects,
        closure_rule(cfg),
    )
    .into_iter()
    .filter(|p| failed.contains(p))
    .collect())
}

/// For each matched photo with no verified pair, its `isolated_top_k` best by S among all the
/// asset's photos that it was never matched with, as (other, photo) pairs.
async fn isolated_pairs(
    tx: &mut Tx,
    asset_id: i64,
    photos: &[images::Image],
    edges: &[Edge],
    matched: &HashSet<(i64, i64)>,
    cfg: &MatchingConfig,
) -> Result<Vec<(i64, i64)>, StoreError> {
    let verified: HashSet<i64> = edges.iter().flat_map(|e| [e.a, e.b]).collect();
    let isolated: Vec<&images::Image> = photos
        .iter()
        .filter(|i| i.indexed_at.is_some() && !verified.contains(&i.id))
        .collect();
    if isolated.is_empty() {
        return Ok(Vec::new());
    }
    let scorer = Scorer::load(tx, asset_id, cfg).await?;
    let mut out = Vec::new();
    let mut asked = HashSet::new();
    for photo in isolated {
        for other in further(&scorer, photo, photos, cfg) {
            // Two isolated photos may each reach for the other: one pair, matched once.
            let key = (photo.id.min(other), photo.id.max(other));
            if !matched.contains(&key) && asked.insert(key) {
                out.push((other, photo.id));
            }
        }
    }
    Ok(out)
}

//! `match`: pairs a photo with the earlier photos of its asset that retrieval chooses (and
//! those that would choose it), through the pairing engine (`pairing.rs`), and stores the
//! overlaps and defect matches it finds. `match_pairs` runs the same on given pairs.

use std::collections::{HashMap, HashSet};

use async_trait::async_trait;

use super::close_graph::verified_edges;
use super::pairing::*;
use super::retrieval::{self, place, Scorer, Scores};
use super::{TaskContext, TaskError, TaskHandler, TaskKind, MASKED_OUT};
use crate::overlaps::placement::Placement;
use crate::overlaps::Photo;
use crate::store::blobs::Blob;
use crate::store::detections::{self, Detection};
use crate::store::images::{self, Stage};
use crate::store::matches::{self, Known};
use crate::store::tasks::Task;

pub struct Match;

impl PairedPhoto {
    async fn load(
        app: &crate::jobs::App,
        image: &images::Image,
        features: Vec<u8>,
    ) -> Result<Self, TaskError> {
        let (utilities, all): (Vec<Detection>, Vec<Detection>) =
            detections::for_image(&app.db, image.id)
                .await?
                .into_iter()
                .partition(|d| MASKED_OUT.contains(&d.class.as_str()));
        Ok(Self {
            features,
            defects: defects_of(all),
            photo: app.blobs.local_file(Blob::Photo(&image.sha256)).await,
            utilities,
        })
    }
}

/// Retrieval: the earlier-indexed photos worth matching with `image`, with their scores. With
/// `matching.retrieval.both_ways`, also each earlier photo that would choose `image` among all
/// the photos it can see now. Retrieval is not symmetric: of a zoomed pair, one photo may rank
/// the other first while the other ranks it far down (uav75's DSC00553 ranks its 1.5× close-up
/// DSC00560b first, DSC00560b ranks DSC00553 20th), and an earlier photo chose before `image`
/// existed.
async fn choose(
    app: &crate::jobs::App,
    image: &images::Image,
    earlier: &[images::Image],
) -> Result<Vec<Scores>, TaskError> {
    let mut db = app.db.read().await?;
    let scorer = Scorer::load(&mut db, image.asset_id, &app.config.matching).await?;
    // Scores only for the photos that can be chosen; the survey gives the capture sequence.
    let mut surveys: HashMap<i64, Vec<Photo>> = HashMap::new();
    for survey in earlier.iter().chain([image]).map(|i| i.survey_id) {
        if let std::collections::hash_map::Entry::Vacant(e) = surveys.entry(survey) {
            let photos = images::for_survey(&mut db, survey).await?;
            e.insert(photos.iter().map(place).collect());
        }
    }
    let ranking = retrieval::ranking(&app.config.matching);
    let mut chosen = scorer.choose(image, earlier, &surveys[&image.survey_id], &ranking);
    if app.config.matching.retrieval.both_ways {
        let mut seen: Vec<images::Image> = earlier.to_vec();
        seen.push(image.clone());
        let picked: HashSet<i64> = chosen.iter().map(|s| s.image_id).collect();
        let back: Vec<images::Image> = earlier
            .iter()
            .filter(|a| !picked.contains(&a.id))
            .filter(|a| {
                scorer
                    .choose(a, &seen, &surveys[&a.survey_id], &ranking)
                    .iter()
                    .any(|s| s.image_id == image.id)
            })
            .cloned()
            .collect();
        chosen.extend(scorer.scores(image, &back, ranking.alpha));
    }
    Ok(chosen)
}

/// Which photos a match task pairs its photo with.
pub(super) enum Partners {
    /// Retrieval's candidates among the photos whose inputs changed before this one's, and
    /// any matched before (their old result is stale now).
    Retrieved,
    /// These, and only these (the overlap graph's closure), and whether this is their last try
    /// (under the quiet asset's placement).
    Given(Vec<i64>, bool),
}

#[async_trait]
impl TaskHandler for Match {
    fn kind(&self) -> TaskKind {
        TaskKind::Match
    }

    async fn run(&self, ctx: &TaskContext, task: &Task) -> Result<(), TaskError> {
        match_photo(ctx, task, Partners::Retrieved).await
    }
}

pub(super) async fn match_photo(
    ctx: &TaskContext,
    task: &Task,
    partners: Partners,
) -> Result<(), TaskError> {
    let app = &ctx.app;
    let image_id = task
        .image_id
        .ok_or_else(|| TaskError::Input("match task without an image".into()))?;
    let Some(image) = images::get(&app.db, image_id).await? else {
        let tx = ctx.begin().await?;
        return ctx.succeed(tx, task).await;
    };
    if image.indexed_at.is_none() {
        return Err(TaskError::Transient("the photo is not indexed yet".into()));
    }
    let read = |id: i64| async move {
        match app.blobs.read(Blob::Features(id)).await? {
            Some(reading) => reading.bytes().await,
            None => Err(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("no features stored for photo {id}"),
            )),
        }
    };
    let own = read(image_id)
        .await
        .map_err(|e| TaskError::Transient(format!("reading features: {e}")))?;
    let own = PairedPhoto::load(app, &image, own).await?;
    let m = &app.config.matching;
    // Where the verified photos place each other: retrieval's candidates are checked against
    // it (the closure's pairs were chosen that way already), and pairs it predicts to overlap
    // are matched again under the prediction when plain matching fails. Retrieval re-matches
    // the photo, so its old pairs place nothing; the closure's pairs add to them.
    let retrieved = matches!(partners, Partners::Retrieved);
    // What each pair's row says at least of how it was matched (see `pair_all`).
    let known = match partners {
        Partners::Retrieved => Known::Nothing,
        Partners::Given(_, false) => Known::Predicted,
        Partners::Given(_, true) => Known::Last,
    };
    let skip = retrieved && m.closure.skip_placed_apart && m.verify.geometric;
    let placement = if skip || (m.closure.guided && m.verify.geometric) {
        let mut edges = verified_edges(&app.db, image.asset_id).await?;
        if retrieved {
            edges.retain(|e| e.a != image_id && e.b != image_id);
        }
        Some(Placement::new(&edges))
    } else {
        None
    };
    // The chosen photos, and the rows they were chosen from (for their files and detections).
    let (chosen, rows): (Vec<Scores>, Vec<images::Image>) = match partners {
        Partners::Retrieved => {
            let older = images::changed_before(&app.db, &image).await?;
            let mut chosen = choose(app, &image, &older).await?;
            for other in matches::paired_with(&app.db, image_id).await? {
                if older.iter().any(|o| o.id == other)
                    && !chosen.iter().any(|c| c.image_id == other)
                {
                    chosen.push(Scores::unscored(other));
                }
            }
            (chosen, older)
        }
        Partners::Given(ids, _) => {
            let mut photos = Vec::new();
            for id in ids {
                if let Some(other) = images::get(&app.db, id).await? {
                    if other.asset_id == image.asset_id
                        && other.indexed_at.is_some()
                        && id != image_id
                    {
                        photos.push(other);
                    }
                }
            }
            let mut db = app.db.read().await?;
            let scorer = Scorer::load(&mut db, image.asset_id, &app.config.matching).await?;
            let chosen = scorer.scores(&image, &photos, app.config.matching.retrieval.alpha);
            (chosen, photos)
        }
    };
    let rows: HashMap<i64, images::Image> = rows.into_iter().map(|i| (i.id, i)).collect();
    let mut candidates = Vec::new();
    for scores in chosen {
        let Ok(features) = read(scores.image_id).await else {
            continue;
        };
        let Some(other) = rows.get(&scores.image_id) else {
            continue;
        };
        let photo = PairedPhoto::load(app, other, features).await?;
        candidates.push(Candidate { scores, photo });
    }
    let others: Vec<i64> = candidates.iter().map(|c| c.scores.image_id).collect();
    let cfg = app.config.matching.clone();
    let results = app
        .cpu
        .run(move || pair_all(image_id, &own, &candidates, &cfg, placement, skip, known))
        .await
        .map_err(|e| TaskError::Transient(format!("match worker: {e}")))?
        .map_err(TaskError::Input)?;

    let mut tx = ctx.begin().await?;
    matches::clear_pairs(&mut tx, image_id, &others).await?;
    for r in &results {
        matches::insert_overlap(&mut tx, image.asset_id, &r.overlap).await?;
        for (a, b, n, agree, points) in &r.defects {
            matches::insert_defect_match(&mut tx, image.asset_id, *a, *b, *n, *agree, points)
                .await?;
        }
    }
    images::set_stage(&mut tx, image_id, Stage::Matched).await?;
    super::after_matches(&mut tx, app, image.asset_id).await?;
    ctx.succeed(tx, task).await
}

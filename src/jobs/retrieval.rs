//! Retrieval: which of the asset's photos a photo is matched with. Each photo is scored against
//! the others from the index (S_SIFT from the bags of words, S_CNN from the descriptors) and
//! the ranking of `overlaps::candidates` picks the ones worth matching.

use std::collections::HashMap;

use crate::config::MatchingConfig;
use crate::overlaps::bow::{cosine, Bag, Weights};
use crate::overlaps::{candidates, fused, Photo, Ranking};
use crate::store::{images, matches, StoreError, Tx};
use trestle_vision::descriptor;

/// A chosen photo and its retrieval scores.
pub struct Scores {
    pub image_id: i64,
    pub s_sift: Option<f64>,
    pub s_cnn: Option<f64>,
    pub s: Option<f64>,
}

impl Scores {
    fn of(photo: &Photo, alpha: f64) -> Self {
        Self {
            image_id: photo.id,
            s_sift: photo.s_sift,
            s_cnn: photo.s_cnn,
            s: fused(photo.s_sift, photo.s_cnn, alpha),
        }
    }

    /// A photo matched again without being retrieved (no scores).
    pub fn unscored(image_id: i64) -> Self {
        Self {
            image_id,
            s_sift: None,
            s_cnn: None,
            s: None,
        }
    }
}

/// What the ranking knows of a photo before it is scored.
pub fn place(i: &images::Image) -> Photo {
    Photo {
        id: i.id,
        survey_id: i.survey_id,
        order: (i.captured_at.clone(), i.id),
        gps: i.gps_lat.zip(i.gps_lon),
        s_sift: None,
        s_cnn: None,
        s_zoom: None,
    }
}

/// The asset's index as retrieval reads it: every photo's bag of words (with the asset's
/// TF-IDF weights) and CNN descriptor. Loaded once, it scores any photo against the others.
pub struct Scorer {
    /// Each photo's TF-IDF vector (weights from all the asset's bags).
    vectors: HashMap<i64, HashMap<u32, f64>>,
    cnn: HashMap<i64, descriptor::Described>,
    /// The surveys whose photos S_zoom is scored for (a pair with a photo of one): the asset's
    /// hand-held (`manual`) surveys, or every survey with `matching.retrieval.zoom_all_surveys`. A
    /// close-up beside an overview is the hand-held case (docs/evaluation.md, "Chosen on
    /// validation surveys").
    zoom_surveys: std::collections::HashSet<i64>,
}

impl Scorer {
    pub async fn load(
        db: &mut Tx,
        asset_id: i64,
        cfg: &MatchingConfig,
    ) -> Result<Self, StoreError> {
        let bags: HashMap<i64, Bag> = matches::words(&mut *db, asset_id)
            .await?
            .into_iter()
            .filter_map(|(id, bytes)| Bag::decode(&bytes).map(|b| (id, b)))
            .collect();
        let weights = Weights::new(bags.values());
        let vectors = bags
            .iter()
            .map(|(&id, bag)| (id, weights.vector(bag)))
            .collect();
        let cnn = matches::descriptors(&mut *db, asset_id)
            .await?
            .into_iter()
            .map(|(id, whole, regions)| {
                let whole = descriptor::decode(&whole);
                let regions = regions
                    .map(|r| descriptor::decode_regions(&r, whole.len()))
                    .unwrap_or_default();
                (id, descriptor::Described { whole, regions })
            })
            .collect();
        let sources = crate::store::surveys::sources(&mut *db, asset_id).await?;
        let zoom_surveys = zoom_surveys(&sources, cfg);
        Ok(Self {
            vectors,
            cnn,
            zoom_surveys,
        })
    }

    /// `others` as retrieval sees them from `image`: S_SIFT and S_CNN.
    pub fn score(&self, image: &images::Image, others: &[images::Image]) -> Vec<Photo> {
        let mine = self.vectors.get(&image.id);
        let my_cnn = self.cnn.get(&image.id);
        others
            .iter()
            .map(|i| Photo {
                s_sift: mine.zip(self.vectors.get(&i.id)).map(|(m, v)| cosine(m, v)),
                s_cnn: my_cnn
                    .zip(self.cnn.get(&i.id))
                    .and_then(|(m, o)| descriptor::similarity(&m.whole, &o.whole)),
                s_zoom: my_cnn
                    .zip(self.cnn.get(&i.id))
                    .filter(|_| {
                        self.zoom_surveys.contains(&image.survey_id)
                            || self.zoom_surveys.contains(&i.survey_id)
                    })
                    .and_then(|(m, o)| descriptor::window_similarity(m, o)),
                ..place(i)
            })
            .collect()
    }

    /// The scores of `others` from `image`, S fused with `alpha`, in their order.
    pub fn scores(
        &self,
        image: &images::Image,
        others: &[images::Image],
        alpha: f64,
    ) -> Vec<Scores> {
        self.score(image, others)
            .iter()
            .map(|o| Scores::of(o, alpha))
            .collect()
    }

    /// The photos of `others` chosen for `image` by `ranking`, in retrieval's order (the
    /// likeliest to verify first), with their scores. `image` itself, if among `others`, is
    /// passed over.
    pub fn choose(
        &self,
        image: &images::Image,
        others: &[images::Image],
        survey: &[Photo],
        ranking: &Ranking,
    ) -> Vec<Scores> {
        let mut scored = self.score(image, others);
        scored.retain(|o| o.id != image.id);
        let keep = candidates(&place(image), &scored, survey, ranking);
        let by_id: HashMap<i64, &Photo> = scored.iter().map(|o| (o.id, o)).collect();
        keep.iter()
            .filter_map(|id| by_id.get(id))
            .map(|o| Scores::of(o, ranking.alpha))
            .collect()
    }
}

/// The surveys of an asset (id → source) whose photos S_zoom is scored for, a pair with a
/// photo of one: the hand-held (`manual`) surveys, or every survey with `zoom_all_surveys`.
pub fn zoom_surveys(
    sources: &HashMap<i64, String>,
    cfg: &MatchingConfig,
) -> std::collections::HashSet<i64> {
    sources
        .iter()
        .filter(|(_, source)| cfg.retrieval.zoom_all_surveys || *source == "manual")
        .map(|(&id, _)| id)
        .collect()
}

/// Retrieval's ranking, from the matching config.
pub fn ranking(cfg: &MatchingConfig) -> Ranking {
    Ranking {
        top_k: cfg.retrieval.top_k,
        alpha: cfg.retrieval.alpha,
        min_score: cfg.retrieval.min_score,
        sequence_neighbours: cfg.retrieval.sequence_neighbours,
        gps_radius_m: cfg.retrieval.gps_radius_m,
        gps_nearest: cfg.retrieval.gps_nearest,
        zoom_top_k: cfg.retrieval.zoom_top_k,
    }
}

/// Retrieval reaching further for a photo that verified no pair: nothing places it, so the
/// closure never proposes a pair of it, and retrieval only ranked the photos indexed before it.
/// Its best `isolated_top_k` by S among every other photo of the asset, earlier or later.
pub fn further(
    scorer: &Scorer,
    image: &images::Image,
    photos: &[images::Image],
    cfg: &MatchingConfig,
) -> Vec<i64> {
    let others: Vec<images::Image> = photos
        .iter()
        .filter(|p| p.id != image.id && p.indexed_at.is_some())
        .cloned()
        .collect();
    let ranking = Ranking {
        top_k: cfg.retrieval.isolated_top_k,
        sequence_neighbours: 0,
        gps_radius_m: 0.0,
        gps_nearest: 0,
        ..ranking(cfg)
    };
    scorer
        .choose(image, &others, &[], &ranking)
        .into_iter()
        .map(|s| s.image_id)
        .collect()
}

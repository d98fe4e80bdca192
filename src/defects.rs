//! An asset's defects as an inspector reads them: each chain (one physical defect) with its
//! occurrences, oldest survey first, its largest occurrence and how its size changed from
//! survey to survey. Loaded once per asset and read as often as needed; no HTTP here.

use std::collections::{BTreeMap, HashMap};

use serde::Serialize;
use utoipa::ToSchema;

use crate::store::chains::{self, Chain};
use crate::store::detections::{self, Detection};
use crate::store::images::{self, Image};
use crate::store::surveys::{self, Survey};
use crate::store::{Db, Page, StoreError};

/// Everything needed to describe an asset's chains.
pub struct AssetDefects {
    chains: Vec<Chain>,
    members: HashMap<i64, Vec<i64>>,
    detections: HashMap<i64, Detection>,
    images: HashMap<i64, Image>,
    surveys: HashMap<i64, Survey>,
}

/// One detection of a chain, in its photo and survey.
#[derive(Clone, Copy)]
pub struct Occurrence<'a> {
    pub detection: &'a Detection,
    pub image: &'a Image,
    pub survey: &'a Survey,
}

/// A defect's size in one survey: its largest occurrence there.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SurveySize {
    pub survey_id: i64,
    pub captured_on: String,
    /// Largest occurrence in that survey, photo pixels.
    pub area_px: i64,
    pub length_px: f64,
    /// The longest occurrence in that survey in mm, where a ruler in its photo gave the scale.
    pub length_mm: Option<f64>,
}

/// One chain, described.
pub struct Defect<'a> {
    pub chain: &'a Chain,
    /// Oldest survey first, then by photo.
    pub occurrences: Vec<Occurrence<'a>>,
    /// One entry per survey it was seen in, oldest first.
    pub growth: Vec<SurveySize>,
    /// Photos it appears in.
    pub images: usize,
}

impl Defect<'_> {
    /// The largest occurrence.
    pub fn representative(&self) -> Option<Occurrence<'_>> {
        self.occurrences
            .iter()
            .copied()
            .max_by_key(|o| o.detection.area)
    }

    pub fn first_seen(&self) -> Option<&str> {
        self.occurrences
            .first()
            .map(|o| o.survey.captured_on.as_str())
    }

    pub fn last_seen(&self) -> Option<&str> {
        self.occurrences
            .last()
            .map(|o| o.survey.captured_on.as_str())
    }

    pub fn survey_ids(&self) -> Vec<i64> {
        self.growth.iter().map(|g| g.survey_id).collect()
    }
}

impl AssetDefects {
    pub async fn load(db: &Db, asset_id: i64) -> Result<Self, StoreError> {
        let (survey_rows, _) = surveys::list(db, asset_id, Page::ALL).await?;
        Ok(Self {
            chains: chains::list(db, asset_id).await?,
            members: chains::members(db, asset_id).await?,
            detections: detections::for_asset(db, asset_id)
                .await?
                .into_iter()
                .map(|d| (d.id, d))
                .collect(),
            images: images::for_asset(db, asset_id)
                .await?
                .into_iter()
                .map(|i| (i.id, i))
                .collect(),
            surveys: survey_rows.into_iter().map(|s| (s.id, s)).collect(),
        })
    }

    pub fn chains(&self) -> &[Chain] {
        &self.chains
    }

    /// The chain's occurrences, oldest survey first.
    pub fn occurrences(&self, chain_id: i64) -> Vec<Occurrence<'_>> {
        let mut out: Vec<Occurrence> = self
            .members
            .get(&chain_id)
            .into_iter()
            .flatten()
            .filter_map(|d| {
                let detection = self.detections.get(d)?;
                let image = self.images.get(&detection.image_id)?;
                let survey = self.surveys.get(&image.survey_id)?;
                Some(Occurrence {
                    detection,
                    image,
                    survey,
                })
            })
            .collect();
        out.sort_by(|a, b| {
            a.survey
                .captured_on
                .cmp(&b.survey.captured_on)
                .then(a.image.id.cmp(&b.image.id))
        });
        out
    }

    pub fn describe<'a>(&'a self, chain: &'a Chain) -> Defect<'a> {
        let occurrences = self.occurrences(chain.id);
        let mut growth: BTreeMap<(String, i64), SurveySize> = BTreeMap::new();
        for o in &occurrences {
            let d = o.detection;
            let g = growth
                .entry((o.survey.captured_on.clone(), o.survey.id))
                .or_insert(SurveySize {
                    survey_id: o.survey.id,
                    captured_on: o.survey.captured_on.clone(),
                    area_px: 0,
                    length_px: 0.0,
                    length_mm: None,
                });
            g.area_px = g.area_px.max(d.area);
            g.length_px = g.length_px.max(d.length_px);
            if let Some(mm) = d.length_mm() {
                g.length_mm = Some(g.length_mm.map_or(mm, |l: f64| l.max(mm)));
            }
        }
        let mut images: Vec<i64> = occurrences.iter().map(|o| o.image.id).collect();
        images.dedup();
        Defect {
            chain,
            images: images.len(),
            growth: growth.into_values().collect(),
            occurrences,
        }
    }
}

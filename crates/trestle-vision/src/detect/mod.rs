//! Detection with a semantic segmentation model (models.toml task `semantic`: logits
//! `[1, C, H, W]`): the photo is cut into overlapping tiles at the model's native scale (thin
//! cracks are lost by downscaling), each tile's class probabilities are blended into the whole
//! photo with weights that fall off towards the tile edges, and every connected region above its
//! class threshold becomes one detection, with its mask, outline and crack measurements.

mod instance;
mod measure;
mod regions;
mod semantic;
#[cfg(test)]
mod tests;

use std::collections::HashMap;
use std::path::Path;

use opencv::core::{Mat, Point, Vector, CV_32F, CV_32S, CV_8U};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use ort::session::Session;
use ort::value::Tensor;

use super::joining;
use crate::manifest::ModelEntry;
use crate::onnx::Sessions;
pub use measure::*;
pub use regions::*;
pub use semantic::*;
use trestle_core::coco;

#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("onnx runtime: {0}")]
    Ort(#[from] ort::Error),
    #[error("the photo could not be read")]
    Unreadable,
    #[error("the model gave an output of shape {0:?}; [1, {1}, {2}, {2}] was expected")]
    Shape(Vec<i64>, usize, u32),
    #[error("{0}")]
    Manifest(String),
}

/// How the model's output becomes probabilities.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Softmax,
    Sigmoid,
    /// The model outputs probabilities already.
    None,
}

/// A class the model reports as detections, with its threshold.
#[derive(Debug, Clone, PartialEq)]
pub struct Reported {
    pub index: usize,
    pub class: String,
    pub threshold: f32,
    /// Hysteresis: regions grow from `threshold` through pixels at or above this.
    pub continue_threshold: Option<f32>,
    /// Fragments whose ends lie within this many pixels and point at each other are joined.
    pub join_gap: Option<f64>,
    /// A fragment whose end points at another's skeleton within this many pixels joins it.
    pub branch_gap: Option<f64>,
    /// Detections whose skeleton is shorter than this (after joining) are dropped.
    pub min_length: Option<f64>,
}

/// A loaded segmentation model: one session per CPU worker, and what the manifest says.
pub struct Segmenter {
    sessions: Sessions,
    pub name: String,
    /// `ModelEntry::version`, recorded on each detection.
    pub version: String,
    pub classes: Vec<String>,
    pub reported: Vec<Reported>,
    pub tile: u32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub activation: Activation,
    pub min_area: u64,
    /// `ModelEntry::max_side`: the long side a photo is scaled down to before tiling.
    pub max_side: Option<u32>,
    /// `ModelEntry::coarse_scale` and `coarse_threshold`: coarse to fine.
    pub gate: Option<Gate>,
    /// `semantic` (tiled, per-pixel classes) or `instance` (one run on the photo scaled to
    /// `tile` on its long side, torchvision Mask R-CNN outputs).
    pub task: Task,
}

/// The two output conventions a detection model may follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    /// Logits or probabilities `[1, C, H, W]`.
    Semantic,
    /// torchvision Mask R-CNN: input `[3, H, W]`; outputs, in order, boxes `[N, 4]`, labels
    /// `[N]` (int64, indexes into `classes`), scores `[N]`, masks `[N, 1, H, W]` (probabilities,
    /// a pixel is in at 0.5).
    Instance,
}

impl std::fmt::Debug for Segmenter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Segmenter")
            .field("name", &self.name)
            .field("version", &self.version)
            .field("classes", &self.classes)
            .field("tile", &self.tile)
            .field("max_side", &self.max_side)
            .field("gate", &self.gate)
            .finish()
    }
}

/// One detected region, in the photo's (EXIF-oriented) pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    pub class: String,
    /// Mean probability over the region.
    pub score: f64,
    pub bbox: [u32; 4],
    pub area: u64,
    /// COCO compressed RLE of the full-size mask.
    pub rle: String,
    /// Simplified outlines, COCO polygon style `[x0, y0, x1, y1, …]`.
    pub polygons: Vec<Vec<f64>>,
    /// Length of the region's skeleton, pixels.
    pub length_px: f64,
    /// Widest point: twice the largest distance from the skeleton to the region's edge, less one.
    pub width_px: f64,
    /// The mask inside `bbox`, row-major, 0 or 1.
    pub crop: Vec<u8>,
}

impl Segmenter {
    /// Builds the model from its manifest entry; `sessions` are opened by the caller.
    pub fn new(entry: &ModelEntry, sessions: Vec<Session>) -> Result<Self, DetectError> {
        let bad = |m: String| DetectError::Manifest(format!("{}: {m}", entry.name));
        let task = match entry.task.as_str() {
            "semantic" => Task::Semantic,
            "instance" => Task::Instance,
            other => return Err(bad(format!("task {other:?} is not a detection task"))),
        };
        if entry.classes.is_empty() {
            return Err(bad("a detection model needs `classes`".into()));
        }
        let tile = match entry.input_size {
            Some([w, h]) if w == h && w >= 32 => w,
            Some(other) => return Err(bad(format!("input_size {other:?}: square tiles only"))),
            None if task == Task::Instance => 800,
            None => 512,
        };
        let reported_names: Vec<String> = if entry.detect.is_empty() {
            entry.classes.iter().skip(1).cloned().collect()
        } else {
            entry.detect.clone()
        };
        let mut reported = Vec::new();
        for class in reported_names {
            let index = entry
                .classes
                .iter()
                .position(|c| *c == class)
                .ok_or_else(|| bad(format!("`detect` names {class:?}, not one of `classes`")))?;
            let threshold = entry.thresholds.get(&class).copied().unwrap_or(0.5);
            if !(0.0..=1.0).contains(&threshold) {
                return Err(bad(format!("threshold of {class:?} is not in [0, 1]")));
            }
            let continue_threshold = entry.continue_thresholds.get(&class).copied();
            if continue_threshold.is_some_and(|low| !(0.0..=threshold).contains(&low)) {
                return Err(bad(format!(
                    "continue threshold of {class:?} is not in [0, its threshold {threshold}]"
                )));
            }
            let gap = |gaps: &std::collections::HashMap<String, f64>, what: &str| {
                let g = gaps.get(&class).copied();
                match g {
                    Some(g) if !(g.is_finite() && (0.0..=10_000.0).contains(&g)) => {
                        Err(bad(format!("{what} of {class:?} is not in [0, 10000] px")))
                    }
                    _ => Ok(g),
                }
            };
            let join_gap = gap(&entry.join_gaps, "join gap")?;
            let branch_gap = gap(&entry.branch_gaps, "branch gap")?;
            let min_length = gap(&entry.min_lengths, "min length")?;
            if branch_gap.is_some() && join_gap.is_none() {
                return Err(bad(format!(
                    "branch gap of {class:?} without a join gap: joining is off for it"
                )));
            }
            reported.push(Reported {
                index,
                class,
                threshold,
                continue_threshold,
                join_gap,
                branch_gap,
                min_length,
            });
        }
        let max_side = match entry.max_side {
            Some(side) if side < 32 => return Err(bad(format!("max_side {side}: at least 32"))),
            Some(_) if task == Task::Instance => {
                return Err(bad(
                    "max_side is for semantic models (instance models scale to input_size)".into(),
                ))
            }
            other => other,
        };
        let gate = match (entry.coarse_scale, entry.coarse_threshold) {
            (None, None) => None,
            (Some(scale), Some(threshold))
                if scale > 0.0
                    && scale < 1.0
                    && (0.0..=1.0).contains(&threshold)
                    && task == Task::Semantic =>
            {
                Some(Gate { scale, threshold })
            }
            _ => {
                return Err(bad(
                    "coarse_scale (in (0, 1)) and coarse_threshold (in [0, 1]) go together, on semantic models"
                        .into(),
                ))
            }
        };
        let activation = match entry.activation.as_deref().unwrap_or("softmax") {
            "softmax" => Activation::Softmax,
            "sigmoid" => Activation::Sigmoid,
            "none" => Activation::None,
            other => {
                return Err(bad(format!(
                    "activation {other:?} (softmax, sigmoid, none)"
                )))
            }
        };
        Ok(Self {
            sessions: Sessions::new(sessions),
            name: entry.name.clone(),
            version: entry.version(),
            classes: entry.classes.clone(),
            reported,
            tile,
            mean: entry.mean.unwrap_or([0.0; 3]),
            std: entry.std.unwrap_or([1.0; 3]),
            activation,
            min_area: entry.min_area.unwrap_or(30),
            max_side,
            gate,
            task,
        })
    }

    /// Detects in an upright 8-bit BGR photo (read once, then given to every model).
    pub fn detect_image(
        &self,
        bgr: &Mat,
        tiling: Tiling,
    ) -> Result<((u32, u32), Vec<Found>), DetectError> {
        let size = (bgr.cols() as u32, bgr.rows() as u32);
        if self.task == Task::Instance {
            return Ok((size, self.detect_instances(bgr)?));
        }
        let probabilities = if tiling.full_resolution {
            self.probabilities(bgr, tiling)?
        } else {
            self.scaled(bgr, tiling, self.max_side, self.gate)?.0
        };
        Ok((size, self.instances(&probabilities)?))
    }
}

/// The photo as 8-bit BGR, EXIF orientation applied (as every mask of the service is drawn).
pub fn read_upright(photo: &Path) -> Result<Mat, DetectError> {
    let path = photo.to_str().ok_or(DetectError::Unreadable)?;
    let bgr = imgcodecs::imread(path, imgcodecs::IMREAD_COLOR)?;
    if bgr.empty() {
        return Err(DetectError::Unreadable);
    }
    Ok(bgr)
}

/// The classes the service knows (and any other a model reports), each with the first loaded
/// model that detects it, if any: what `GET /v1/models` reports ("corrosion: no bundled model").
pub fn coverage<'a>(
    known: &[&'a str],
    segmenters: &'a [std::sync::Arc<Segmenter>],
) -> Vec<(&'a str, Option<&'a Segmenter>)> {
    let mut by_class: HashMap<&str, &Segmenter> = HashMap::new();
    let mut extra: Vec<&str> = Vec::new();
    for s in segmenters {
        for r in &s.reported {
            by_class.entry(r.class.as_str()).or_insert(s);
            if !known.contains(&r.class.as_str()) && !extra.contains(&r.class.as_str()) {
                extra.push(r.class.as_str());
            }
        }
    }
    known
        .iter()
        .chain(&extra)
        .map(|c| (*c, by_class.get(c).copied()))
        .collect()
}

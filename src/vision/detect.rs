//! Detection with a semantic segmentation model (models.toml task `semantic`: logits
//! `[1, C, H, W]`): the photo is cut into overlapping tiles at the model's native scale (thin
//! cracks are lost by downscaling), each tile's class probabilities are blended into the whole
//! photo with weights that fall off towards the tile edges, and every connected region above its
//! class threshold becomes one detection, with its mask, outline and crack measurements.

use std::collections::HashMap;
use std::path::Path;

use opencv::core::{Mat, Point, Vector, CV_32F, CV_32S, CV_8U};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use ort::session::Session;
use ort::value::Tensor;

use super::joining;
use super::runtime::{ModelEntry, Sessions};
use crate::coco;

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

/// How a photo is cut into tiles. `tile = 0` uses the model's native input size.
#[derive(Debug, Clone, Copy)]
pub struct Tiling {
    pub tile: u32,
    pub overlap: u32,
    /// Every model on every tile at full resolution, whatever its manifest entry says of a
    /// reduced scale (`max_side`, a coarse-to-fine gate): `detection.full_resolution`, the
    /// reference path.
    pub full_resolution: bool,
}

impl Tiling {
    /// The tile side for a model whose native input is `native` (`tile = 0`: native).
    pub fn side(&self, native: u32) -> u32 {
        if self.tile == 0 {
            native
        } else {
            self.tile
        }
    }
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

/// Per-pixel probabilities of the reported classes over the whole photo, row-major.
pub struct Probabilities {
    pub width: u32,
    pub height: u32,
    /// One map per entry of `Segmenter::reported`, in that order.
    pub maps: Vec<Vec<f32>>,
}

impl Probabilities {
    /// Whether any reported class reaches `threshold` within the `tile`-sized square at
    /// (`x0`, `y0`) (clipped to the photo).
    pub fn reaches(&self, x0: u32, y0: u32, tile: u32, threshold: f32) -> bool {
        let (x1, y1) = ((x0 + tile).min(self.width), (y0 + tile).min(self.height));
        let w = self.width as usize;
        self.maps.iter().any(|map| {
            (y0..y1).any(|y| {
                let row = y as usize * w;
                map[row + x0 as usize..row + x1 as usize]
                    .iter()
                    .any(|&v| v >= threshold)
            })
        })
    }
}

/// Coarse to fine (models.toml `coarse_scale`, `coarse_threshold`): see
/// [`Segmenter::probabilities_gated`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gate {
    /// The coarse pass's scale of the photo, in (0, 1).
    pub scale: f32,
    pub threshold: f32,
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
                if max_side.is_some() {
                    return Err(bad("coarse_scale with max_side: one scale rule at a time".into()));
                }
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
        } else if let Some(gate) = self.gate {
            self.probabilities_gated(bgr, tiling, gate)?.0
        } else {
            self.probabilities_at(bgr, tiling, self.max_side)?
        };
        Ok((size, self.instances(&probabilities)?))
    }

    /// [`Self::probabilities`] with the photo first scaled down to `max_side` on its long side
    /// (where it is longer), and the probabilities scaled back up (bilinear) to the photo.
    pub fn probabilities_at(
        &self,
        bgr: &Mat,
        tiling: Tiling,
        max_side: Option<u32>,
    ) -> Result<Probabilities, DetectError> {
        let (width, height) = (bgr.cols(), bgr.rows());
        let long = width.max(height);
        let Some(side) = max_side.filter(|&s| long > s as i32) else {
            return self.probabilities(bgr, tiling);
        };
        let scale = f64::from(side) / f64::from(long);
        let size = opencv::core::Size::new(
            ((f64::from(width) * scale).round() as i32).max(1),
            ((f64::from(height) * scale).round() as i32).max(1),
        );
        let mut small = Mat::default();
        imgproc::resize(bgr, &mut small, size, 0.0, 0.0, imgproc::INTER_AREA)?;
        let reduced = self.probabilities(&small, tiling)?;
        let full = opencv::core::Size::new(width, height);
        let mut maps = Vec::with_capacity(reduced.maps.len());
        for map in &reduced.maps {
            let m = Mat::new_rows_cols_with_data(size.height, size.width, map)?;
            let mut up = Mat::default();
            imgproc::resize(&m, &mut up, full, 0.0, 0.0, imgproc::INTER_LINEAR)?;
            maps.push(up.data_typed::<f32>()?.to_vec());
        }
        Ok(Probabilities {
            width: width as u32,
            height: height as u32,
            maps,
        })
    }

    /// An instance model on the whole photo, scaled down to `tile` on its long side; each
    /// instance over its class threshold is one detection, its mask scaled back up.
    pub fn detect_instances(&self, bgr: &Mat) -> Result<Vec<Found>, DetectError> {
        let (width, height) = (bgr.cols() as u32, bgr.rows() as u32);
        let scale = (f64::from(self.tile) / f64::from(width.max(height))).min(1.0);
        let (sw, sh) = (
            ((f64::from(width) * scale).round() as u32).max(1),
            ((f64::from(height) * scale).round() as u32).max(1),
        );
        let mut small = Mat::default();
        imgproc::resize(
            bgr,
            &mut small,
            opencv::core::Size::new(sw as i32, sh as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        let small = if small.is_continuous() {
            small
        } else {
            small.try_clone()?
        };
        let bytes = small.data_bytes()?;
        let (w, h) = (sw as usize, sh as usize);
        let mut input = vec![0f32; 3 * w * h];
        for p in 0..w * h {
            for c in 0..3 {
                let v = f32::from(bytes[p * 3 + 2 - c]) / 255.0;
                input[c * w * h + p] = (v - self.mean[c]) / self.std[c];
            }
        }
        let tensor = Tensor::from_array(([3usize, h, w], input))?;
        let mut session = self.sessions.get();
        let outputs = session.run(ort::inputs![tensor])?;
        let shape_error = |i: usize, dims: Vec<i64>| {
            DetectError::Manifest(format!(
                "{}: output {i} has shape {dims:?}, not the Mask R-CNN convention",
                self.name
            ))
        };
        let (_, boxes) = outputs[0].try_extract_tensor::<f32>()?;
        let (_, labels) = outputs[1].try_extract_tensor::<i64>()?;
        let (_, scores) = outputs[2].try_extract_tensor::<f32>()?;
        let (mask_shape, masks) = outputs[3].try_extract_tensor::<f32>()?;
        let n = scores.len();
        let dims: Vec<i64> = mask_shape.iter().copied().collect();
        if labels.len() != n || boxes.len() != 4 * n || dims != [n as i64, 1, h as i64, w as i64] {
            return Err(shape_error(3, dims));
        }
        let mut found = Vec::new();
        for i in 0..n {
            let Some(class) = usize::try_from(labels[i])
                .ok()
                .and_then(|l| self.reported.iter().find(|r| r.index == l))
            else {
                continue;
            };
            if scores[i] < class.threshold {
                continue;
            }
            let mask = &masks[i * w * h..(i + 1) * w * h];
            // The full-resolution crop under the instance's mask, by nearest sampling.
            let on = |x: u32, y: u32| {
                let sx = ((f64::from(x) + 0.5) * scale) as usize;
                let sy = ((f64::from(y) + 0.5) * scale) as usize;
                mask[sy.min(h - 1) * w + sx.min(w - 1)] >= 0.5
            };
            let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
            for sy in 0..h {
                for sx in 0..w {
                    if mask[sy * w + sx] >= 0.5 {
                        x0 = x0.min(((sx as f64) / scale).floor() as u32);
                        y0 = y0.min(((sy as f64) / scale).floor() as u32);
                        x1 = x1.max((((sx + 1) as f64) / scale).ceil() as u32);
                        y1 = y1.max((((sy + 1) as f64) / scale).ceil() as u32);
                    }
                }
            }
            if x0 == u32::MAX {
                continue;
            }
            let (x1, y1) = (x1.min(width), y1.min(height));
            let (cw, ch) = (x1 - x0, y1 - y0);
            let mut crop = vec![0u8; (cw * ch) as usize];
            for y in 0..ch {
                for x in 0..cw {
                    crop[(y * cw + x) as usize] = u8::from(on(x0 + x, y0 + y));
                }
            }
            let Some(bbox) = tight_box(&crop, cw, ch) else {
                continue;
            };
            let [bx, by, bw, bh] = bbox;
            let tight: Vec<u8> = (by..by + bh)
                .flat_map(|y| (bx..bx + bw).map(move |x| (x, y)))
                .map(|(x, y)| crop[(y * cw + x) as usize])
                .collect();
            let area = tight.iter().map(|&v| u64::from(v)).sum::<u64>();
            if area < self.min_area {
                continue;
            }
            found.push(measure(
                &tight,
                [x0 + bx, y0 + by, bw, bh],
                (width, height),
                &class.class,
                f64::from(scores[i]),
                area,
            )?);
        }
        Ok(found)
    }

    /// Runs the model tile by tile over an 8-bit BGR image.
    pub fn probabilities(&self, bgr: &Mat, tiling: Tiling) -> Result<Probabilities, DetectError> {
        Ok(self.tiled(bgr, tiling, None)?.0)
    }

    /// Coarse to fine: the model first runs on the photo scaled down by `gate.scale`, and then
    /// at full resolution only on the tiles where that coarse pass gives a reported class at
    /// least `gate.threshold` somewhere in the tile; every other pixel keeps the coarse
    /// probabilities (below the gate, so below any class threshold at or above it). A photo
    /// that fits in one tile gets the full pass alone. Returns the probabilities and the
    /// full-resolution tiles run, of all.
    pub fn probabilities_gated(
        &self,
        bgr: &Mat,
        tiling: Tiling,
        gate: Gate,
    ) -> Result<(Probabilities, usize, usize), DetectError> {
        let long = bgr.cols().max(bgr.rows()).max(1) as u32;
        if long <= tiling.side(self.tile) {
            return self.tiled(bgr, tiling, None);
        }
        let side = ((f64::from(long) * f64::from(gate.scale)).round() as u32).max(32);
        let coarse = self.probabilities_at(bgr, tiling, Some(side))?;
        self.tiled(bgr, tiling, Some((&coarse, gate.threshold)))
    }

    /// The tiled pass, with the tiles run and of all; with a gate (coarse probabilities of the
    /// same photo and a threshold), only over the tiles the gate opens, the other pixels taking
    /// the coarse values.
    pub fn tiled(
        &self,
        bgr: &Mat,
        tiling: Tiling,
        gate: Option<(&Probabilities, f32)>,
    ) -> Result<(Probabilities, usize, usize), DetectError> {
        let tile = tiling.side(self.tile);
        let overlap = tiling.overlap.min(tile / 2);
        let (width, height) = (bgr.cols() as u32, bgr.rows() as u32);
        let continuous = if bgr.is_continuous() {
            None
        } else {
            Some(bgr.try_clone()?)
        };
        let bytes = continuous.as_ref().unwrap_or(bgr).data_bytes()?;
        let n = (width as usize) * (height as usize);
        let mut maps = vec![vec![0f32; n]; self.reported.len()];
        let mut weights = vec![0f32; n];
        let ramp = ramp(tile, overlap);
        let t = tile as usize;
        let mut input = vec![0f32; 3 * t * t];
        let mut session = self.sessions.get();
        let (ys, xs) = (starts(height, tile, overlap), starts(width, tile, overlap));
        let (mut run, all) = (0usize, ys.len() * xs.len());
        for &y0 in &ys {
            for &x0 in &xs {
                if let Some((coarse, threshold)) = gate {
                    if !coarse.reaches(x0, y0, tile, threshold) {
                        continue;
                    }
                }
                run += 1;
                // Past the photo's edge (a photo smaller than a tile), mirror it.
                for ty in 0..t {
                    let sy = mirror(y0 as i64 + ty as i64, height);
                    for tx in 0..t {
                        let sx = mirror(x0 as i64 + tx as i64, width);
                        let at = (sy * width as usize + sx) * 3;
                        for c in 0..3 {
                            // OpenCV holds BGR; models take RGB.
                            let v = f32::from(bytes[at + 2 - c]) / 255.0;
                            input[c * t * t + ty * t + tx] = (v - self.mean[c]) / self.std[c];
                        }
                    }
                }
                let tensor = Tensor::from_array(([1usize, 3, t, t], input.clone()))?;
                let outputs = session.run(ort::inputs![tensor])?;
                let (shape, logits) = outputs[0].try_extract_tensor::<f32>()?;
                let dims: Vec<i64> = shape.iter().copied().collect();
                let classes = self.classes.len();
                if dims != [1, classes as i64, t as i64, t as i64] {
                    return Err(DetectError::Shape(dims, classes, tile));
                }
                let plane = t * t;
                for ty in 0..t {
                    let y = y0 as usize + ty;
                    if y >= height as usize {
                        break;
                    }
                    for tx in 0..t {
                        let x = x0 as usize + tx;
                        if x >= width as usize {
                            break;
                        }
                        let p = ty * t + tx;
                        let w = ramp[ty] * ramp[tx];
                        let at = y * width as usize + x;
                        weights[at] += w;
                        let denominator = match self.activation {
                            Activation::Softmax => {
                                let max = (0..classes)
                                    .map(|c| logits[c * plane + p])
                                    .fold(f32::NEG_INFINITY, f32::max);
                                let sum: f32 = (0..classes)
                                    .map(|c| (logits[c * plane + p] - max).exp())
                                    .sum();
                                Some((max, sum))
                            }
                            _ => None,
                        };
                        for (map, r) in maps.iter_mut().zip(&self.reported) {
                            let v = logits[r.index * plane + p];
                            let prob = match (self.activation, denominator) {
                                (Activation::Softmax, Some((max, sum))) => (v - max).exp() / sum,
                                (Activation::Sigmoid, _) => 1.0 / (1.0 + (-v).exp()),
                                _ => v,
                            };
                            map[at] += w * prob;
                        }
                    }
                }
            }
        }
        drop(session);
        for (k, map) in maps.iter_mut().enumerate() {
            let coarse = gate.map(|(c, _)| &c.maps[k]);
            for (i, (v, w)) in map.iter_mut().zip(&weights).enumerate() {
                match coarse {
                    // No full-resolution tile covers the pixel.
                    Some(c) if *w == 0.0 => *v = c[i],
                    _ => *v /= w.max(1e-12),
                }
            }
        }
        Ok((
            Probabilities {
                width,
                height,
                maps,
            },
            run,
            all,
        ))
    }

    /// Connected regions above each class's threshold (grown through its continue threshold
    /// where it has one), small ones dropped, and fragments that continue each other joined
    /// where the class has a join gap (see [`super::joining`]).
    pub fn instances(&self, probabilities: &Probabilities) -> Result<Vec<Found>, DetectError> {
        found_in(probabilities, &self.reported, self.min_area)
    }
}

/// [`Segmenter::instances`] with the classes' thresholds and join gaps given: what the detection
/// bench sweeps.
pub fn found_in(
    probabilities: &Probabilities,
    reported: &[Reported],
    min_area: u64,
) -> Result<Vec<Found>, DetectError> {
    let mut found = Vec::new();
    let (width, height) = (probabilities.width, probabilities.height);
    for (map, reported) in probabilities.maps.iter().zip(reported) {
        let binary: Vec<u8> = match reported.continue_threshold {
            Some(low) => joining::hysteresis(map, width, height, reported.threshold, low),
            None => map
                .iter()
                .map(|&p| u8::from(p >= reported.threshold))
                .collect(),
        };
        let regions = regions(&binary, width, height, map, &reported.class, min_area)?;
        found.extend(match reported.join_gap {
            Some(gap) => join(regions, gap, reported.branch_gap, (width, height))?,
            None => regions,
        });
    }
    Ok(found)
}

/// Fragments that continue or run into each other ([`joining::groups`]) merged into one
/// detection each: the union of their masks, measured anew, scored by the area-weighted mean.
pub fn join(
    fragments: Vec<Found>,
    gap: f64,
    branch_gap: Option<f64>,
    size: (u32, u32),
) -> Result<Vec<Found>, DetectError> {
    if fragments.len() < 2 {
        return Ok(fragments);
    }
    let seen: Vec<joining::Fragment> = fragments
        .iter()
        .map(|f| {
            let [x0, y0, w, h] = f.bbox;
            let (skeleton, pw, ph) = skeleton(&f.crop, w, h);
            // The padded skeleton starts one pixel up and left of the box.
            let origin = (f64::from(x0) - 1.0, f64::from(y0) - 1.0);
            let pixels = skeleton
                .iter()
                .enumerate()
                .filter(|(_, &v)| v != 0)
                .map(|(i, _)| (origin.0 + (i % pw) as f64, origin.1 + (i / pw) as f64))
                .collect();
            joining::Fragment::new(joining::ends(&skeleton, pw, ph, origin), pixels)
        })
        .collect();
    let group = joining::groups(&seen, gap, branch_gap);
    let count = group.iter().max().map_or(0, |g| g + 1);
    let mut members: Vec<Vec<Found>> = (0..count).map(|_| Vec::new()).collect();
    for (f, g) in fragments.into_iter().zip(group) {
        members[g].push(f);
    }
    let mut out = Vec::with_capacity(count);
    for mut parts in members {
        if parts.len() == 1 {
            out.extend(parts.pop());
            continue;
        }
        let x0 = parts.iter().map(|f| f.bbox[0]).min().unwrap_or(0);
        let y0 = parts.iter().map(|f| f.bbox[1]).min().unwrap_or(0);
        let x1 = parts
            .iter()
            .map(|f| f.bbox[0] + f.bbox[2])
            .max()
            .unwrap_or(0);
        let y1 = parts
            .iter()
            .map(|f| f.bbox[1] + f.bbox[3])
            .max()
            .unwrap_or(0);
        let (cw, ch) = (x1 - x0, y1 - y0);
        let mut crop = vec![0u8; (cw * ch) as usize];
        let (mut area, mut weighted) = (0u64, 0f64);
        for f in &parts {
            let [fx, fy, fw, fh] = f.bbox;
            for y in 0..fh {
                for x in 0..fw {
                    if f.crop[(y * fw + x) as usize] != 0 {
                        crop[((fy - y0 + y) * cw + fx - x0 + x) as usize] = 1;
                    }
                }
            }
            area += f.area;
            weighted += f.score * f.area as f64;
        }
        let class = parts[0].class.clone();
        out.push(measure(
            &crop,
            [x0, y0, cw, ch],
            size,
            &class,
            weighted / area.max(1) as f64,
            area,
        )?);
    }
    Ok(out)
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

/// Where tiles start along one side: the first at 0, the last flush with the end, evenly spaced
/// so neighbours overlap by at least `overlap`.
pub fn starts(len: u32, tile: u32, overlap: u32) -> Vec<u32> {
    if len <= tile {
        return vec![0];
    }
    let stride = (tile - overlap).max(1);
    let n = (len - overlap).div_ceil(stride).max(2);
    let span = f64::from(len - tile);
    (0..n)
        .map(|i| (span * f64::from(i) / f64::from(n - 1)).round() as u32)
        .collect()
}

/// Blending weight across a tile: 1 in the middle, falling linearly over `overlap` pixels to
/// the edges (never quite 0, so a pixel seen by one tile only keeps its value).
fn ramp(tile: u32, overlap: u32) -> Vec<f32> {
    let o = overlap.max(1) as f32;
    (0..tile)
        .map(|i| {
            let from_edge = (i.min(tile - 1 - i) as f32 + 0.5) / o;
            from_edge.clamp(0.01, 1.0)
        })
        .collect()
}

/// Reflects an index past either end back into `0..len` (len ≥ 1).
fn mirror(i: i64, len: u32) -> usize {
    let len = i64::from(len);
    if len == 1 {
        return 0;
    }
    let period = 2 * (len - 1);
    let m = i.rem_euclid(period);
    (if m < len { m } else { period - m }) as usize
}

/// Every 8-connected region of `binary` with at least `min_area` pixels, measured.
pub fn regions(
    binary: &[u8],
    width: u32,
    height: u32,
    probability: &[f32],
    class: &str,
    min_area: u64,
) -> Result<Vec<Found>, DetectError> {
    let image = mask_mat(binary, width as usize, height as usize)?;
    let mut labels = Mat::default();
    let mut stats = Mat::default();
    let mut centroids = Mat::default();
    let n = imgproc::connected_components_with_stats(
        &image,
        &mut labels,
        &mut stats,
        &mut centroids,
        8,
        CV_32S,
    )?;
    drop(image);
    let labels: &[i32] = labels.data_typed()?;
    let mut out = Vec::new();
    for id in 1..n {
        let stat = |k: i32| -> Result<i32, opencv::Error> { Ok(*stats.at_2d::<i32>(id, k)?) };
        let area = stat(imgproc::CC_STAT_AREA)? as u64;
        if area < min_area {
            continue;
        }
        let (x0, y0) = (
            stat(imgproc::CC_STAT_LEFT)? as u32,
            stat(imgproc::CC_STAT_TOP)? as u32,
        );
        let (cw, ch) = (
            stat(imgproc::CC_STAT_WIDTH)? as u32,
            stat(imgproc::CC_STAT_HEIGHT)? as u32,
        );
        let mut crop = vec![0u8; (cw * ch) as usize];
        let mut sum = 0f64;
        for y in 0..ch {
            for x in 0..cw {
                let at = ((y0 + y) * width + x0 + x) as usize;
                if labels[at] == id {
                    crop[(y * cw + x) as usize] = 1;
                    sum += f64::from(probability[at]);
                }
            }
        }
        out.push(measure(
            &crop,
            [x0, y0, cw, ch],
            (width, height),
            class,
            sum / area as f64,
            area,
        )?);
    }
    Ok(out)
}

/// One detection from its mask, cropped to `[x0, y0, w, h]` of a photo of `size`.
fn measure(
    crop: &[u8],
    [x0, y0, cw, ch]: [u32; 4],
    (width, height): (u32, u32),
    class: &str,
    score: f64,
    area: u64,
) -> Result<Found, DetectError> {
    let (length_px, width_px) = skeleton_measure(crop, cw, ch)?;
    Ok(Found {
        class: class.to_string(),
        score,
        bbox: [x0, y0, cw, ch],
        area,
        rle: coco::rle_of_crop(width, height, [x0, y0, cw, ch], crop),
        polygons: outline(crop, cw, ch, x0, y0)?,
        length_px,
        width_px,
        crop: crop.to_vec(),
    })
}

/// `[x, y, w, h]` of the set pixels of a crop, None when it is empty.
fn tight_box(crop: &[u8], w: u32, h: u32) -> Option<[u32; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for y in 0..h {
        for x in 0..w {
            if crop[(y * w + x) as usize] != 0 {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
    }
    (x0 != u32::MAX).then(|| [x0, y0, x1 - x0 + 1, y1 - y0 + 1])
}

/// A row-major 8-bit buffer as an OpenCV matrix of `height` rows.
fn mask_mat(data: &[u8], width: usize, height: usize) -> Result<Mat, DetectError> {
    let mut mat = Mat::new_rows_cols_with_default(
        height as i32,
        width as i32,
        CV_8U,
        opencv::core::Scalar::all(0.0),
    )?;
    mat.data_bytes_mut()?.copy_from_slice(data);
    Ok(mat)
}

/// Outer contours of a crop, simplified (Douglas-Peucker, 1 px), in photo pixels.
fn outline(crop: &[u8], w: u32, h: u32, x0: u32, y0: u32) -> Result<Vec<Vec<f64>>, DetectError> {
    let mat = mask_mat(crop, w as usize, h as usize)?;
    let mut contours: Vector<Vector<Point>> = Vector::new();
    imgproc::find_contours(
        &mat,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_SIMPLE,
        Point::new(x0 as i32, y0 as i32),
    )?;
    let mut out = Vec::new();
    for contour in contours.iter() {
        let mut simple: Vector<Point> = Vector::new();
        imgproc::approx_poly_dp(&contour, &mut simple, 1.0, true)?;
        // A COCO polygon needs three points; a 1-2 px blob keeps its raw contour or is boxed.
        let points: Vec<Point> = if simple.len() >= 3 {
            simple.to_vec()
        } else if contour.len() >= 3 {
            contour.to_vec()
        } else {
            let p = contour.get(0)?;
            vec![p, Point::new(p.x + 1, p.y), Point::new(p.x + 1, p.y + 1)]
        };
        out.push(
            points
                .iter()
                .flat_map(|p| [f64::from(p.x), f64::from(p.y)])
                .collect(),
        );
    }
    Ok(out)
}

/// Skeleton length (8-connected steps, diagonals √2) and widest point of a crop mask.
pub fn skeleton_measure(crop: &[u8], w: u32, h: u32) -> Result<(f64, f64), DetectError> {
    let padded = padded(crop, w, h);
    let (pw, ph) = (w as usize + 2, h as usize + 2);
    let mat = mask_mat(&padded, pw, ph)?;
    let mut dist = Mat::default();
    imgproc::distance_transform(
        &mat,
        &mut dist,
        imgproc::DIST_L2,
        imgproc::DIST_MASK_PRECISE,
        CV_32F,
    )?;
    let dist: &[f32] = dist.data_typed()?;
    let skeleton = thin(padded, pw, ph);
    let on = |x: usize, y: usize| skeleton[y * pw + x] != 0;
    let mut length = 0f64;
    let mut widest = 0f32;
    for y in 1..ph - 1 {
        for x in 1..pw - 1 {
            if !on(x, y) {
                continue;
            }
            widest = widest.max(dist[y * pw + x]);
            // Each link once: right and down count 1; a diagonal counts √2 unless an
            // orthogonal path already joins the two pixels.
            length += f64::from(u8::from(on(x + 1, y))) + f64::from(u8::from(on(x, y + 1)));
            if on(x + 1, y + 1) && !on(x + 1, y) && !on(x, y + 1) {
                length += std::f64::consts::SQRT_2;
            }
            if on(x - 1, y + 1) && !on(x - 1, y) && !on(x, y + 1) {
                length += std::f64::consts::SQRT_2;
            }
        }
    }
    // A lone pixel (or a 2×2 blob thinned to one) still has the length of one pixel.
    let length = length.max(f64::from(u8::from(skeleton.iter().any(|&v| v != 0))));
    Ok((length, (2.0 * f64::from(widest) - 1.0).max(1.0)))
}

/// A crop mask padded by one pixel all round, so that the region never touches the border.
fn padded(crop: &[u8], w: u32, h: u32) -> Vec<u8> {
    let (pw, ph) = (w as usize + 2, h as usize + 2);
    let mut padded = vec![0u8; pw * ph];
    for y in 0..h as usize {
        for x in 0..w as usize {
            padded[(y + 1) * pw + x + 1] = crop[y * w as usize + x];
        }
    }
    padded
}

/// The skeleton of a crop mask, padded by one pixel all round, with its width and height.
fn skeleton(crop: &[u8], w: u32, h: u32) -> (Vec<u8>, usize, usize) {
    let (pw, ph) = (w as usize + 2, h as usize + 2);
    (thin(padded(crop, w, h), pw, ph), pw, ph)
}

/// Zhang-Suen thinning of a 0/1 image whose border is 0.
fn thin(mut img: Vec<u8>, w: usize, h: usize) -> Vec<u8> {
    let mut changed = true;
    let mut remove = Vec::new();
    while changed {
        changed = false;
        for pass in 0..2 {
            remove.clear();
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    if img[y * w + x] == 0 {
                        continue;
                    }
                    let p = |dx: i64, dy: i64| {
                        img[((y as i64 + dy) as usize) * w + (x as i64 + dx) as usize]
                    };
                    // Neighbours clockwise from north: P2..P9.
                    let n = [
                        p(0, -1),
                        p(1, -1),
                        p(1, 0),
                        p(1, 1),
                        p(0, 1),
                        p(-1, 1),
                        p(-1, 0),
                        p(-1, -1),
                    ];
                    let b: u8 = n.iter().sum();
                    if !(2..=6).contains(&b) {
                        continue;
                    }
                    let a = (0..8).filter(|&i| n[i] == 0 && n[(i + 1) % 8] == 1).count();
                    if a != 1 {
                        continue;
                    }
                    let (p2, p4, p6, p8) = (n[0], n[2], n[4], n[6]);
                    let ok = if pass == 0 {
                        p2 * p4 * p6 == 0 && p4 * p6 * p8 == 0
                    } else {
                        p2 * p4 * p8 == 0 && p2 * p6 * p8 == 0
                    };
                    if ok {
                        remove.push(y * w + x);
                    }
                }
            }
            for &i in &remove {
                img[i] = 0;
            }
            changed |= !remove.is_empty();
        }
    }
    img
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_cover_the_side_and_overlap() {
        assert_eq!(starts(300, 512, 64), vec![0]);
        assert_eq!(starts(512, 512, 64), vec![0]);
        let s = starts(4000, 512, 64);
        assert_eq!(*s.first().unwrap(), 0);
        assert_eq!(*s.last().unwrap(), 4000 - 512);
        for pair in s.windows(2) {
            assert!(pair[1] - pair[0] <= 512 - 64, "{s:?}");
        }
        assert_eq!(mirror(-1, 10), 1);
        assert_eq!(mirror(10, 10), 8);
        assert_eq!(mirror(5, 1), 0);
    }

    #[test]
    fn a_line_measures_its_length_and_width() {
        // A 3-px-wide horizontal bar, 40 px long.
        let (w, h) = (40u32, 5u32);
        let mut crop = vec![0u8; (w * h) as usize];
        for y in 1..4 {
            for x in 0..w {
                crop[(y * w + x) as usize] = 1;
            }
        }
        let (length, width) = skeleton_measure(&crop, w, h).unwrap();
        assert!((34.0..=40.0).contains(&length), "{length}");
        assert!((2.5..=3.5).contains(&width), "{width}");
        // A 1-px diagonal of 20 pixels: length 19·√2.
        let mut diag = vec![0u8; 400];
        for i in 0..20 {
            diag[i * 20 + i] = 1;
        }
        let (length, width) = skeleton_measure(&diag, 20, 20).unwrap();
        assert!(
            (length - 19.0 * std::f64::consts::SQRT_2).abs() < 1.5,
            "{length}"
        );
        assert_eq!(width, 1.0);
    }

    #[test]
    fn regions_are_split_measured_and_small_ones_dropped() {
        let (w, h) = (60u32, 30u32);
        let mut binary = vec![0u8; (w * h) as usize];
        let mut prob = vec![0.1f32; (w * h) as usize];
        for x in 5..45 {
            binary[(10 * w + x) as usize] = 1;
            prob[(10 * w + x) as usize] = 0.9;
        }
        // A 2×2 speck, under the minimum area.
        for (x, y) in [(50, 20), (51, 20), (50, 21), (51, 21)] {
            binary[(y * w + x) as usize] = 1;
        }
        let found = regions(&binary, w, h, &prob, "crack", 10).unwrap();
        assert_eq!(found.len(), 1);
        let f = &found[0];
        assert_eq!(f.bbox, [5, 10, 40, 1]);
        assert_eq!(f.area, 40);
        assert!((f.score - 0.9).abs() < 1e-6);
        assert!((f.length_px - 39.0).abs() < 1.01, "{}", f.length_px);
        let mask = coco::Mask::from_rle([h, w], &f.rle).unwrap();
        assert_eq!(mask.area(), 40);
        assert!(mask.get(5, 10) && mask.get(44, 10) && !mask.get(45, 10));
        assert!(!f.polygons.is_empty() && f.polygons[0].len() >= 6);
    }
}

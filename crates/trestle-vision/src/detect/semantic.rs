//! Semantic segmentation, tile by tile: overlapping tiles at the model's native scale, their
//! probabilities blended with weights that fall off towards the tile edges, and the regions above
//! each class's threshold.

use super::*;

impl Segmenter {
    /// [`Self::probabilities`] with the photo first scaled down to `max_side` on its long side
    /// (where it is longer), and the probabilities scaled back up (bilinear) to the photo.
    pub fn probabilities_at(
        &self,
        bgr: &Mat,
        tiling: Tiling,
        max_side: Option<u32>,
    ) -> Result<Probabilities, DetectError> {
        Ok(self.scaled(bgr, tiling, max_side, None)?.0)
    }

    /// The model's pass over a photo as its manifest entry asks: scaled down to `max_side`
    /// (where set and the photo is longer), then coarse to fine by `gate` (where set) over that
    /// scaled photo, the probabilities scaled back up to the photo. Returns them with the tiles
    /// run at the pass's own scale, of all.
    pub fn scaled(
        &self,
        bgr: &Mat,
        tiling: Tiling,
        max_side: Option<u32>,
        gate: Option<Gate>,
    ) -> Result<(Probabilities, usize, usize), DetectError> {
        let pass = |image: &Mat| match gate {
            Some(gate) => self.probabilities_gated(image, tiling, gate),
            None => self.tiled(image, tiling, None),
        };
        let (width, height) = (bgr.cols(), bgr.rows());
        let long = width.max(height);
        let Some(side) = max_side.filter(|&s| long > s as i32) else {
            return pass(bgr);
        };
        let scale = f64::from(side) / f64::from(long);
        let size = opencv::core::Size::new(
            ((f64::from(width) * scale).round() as i32).max(1),
            ((f64::from(height) * scale).round() as i32).max(1),
        );
        let mut small = Mat::default();
        imgproc::resize(bgr, &mut small, size, 0.0, 0.0, imgproc::INTER_AREA)?;
        let (reduced, run, all) = pass(&small)?;
        let full = opencv::core::Size::new(width, height);
        let mut maps = Vec::with_capacity(reduced.maps.len());
        for map in &reduced.maps {
            let m = Mat::new_rows_cols_with_data(size.height, size.width, map)?;
            let mut up = Mat::default();
            imgproc::resize(&m, &mut up, full, 0.0, 0.0, imgproc::INTER_LINEAR)?;
            maps.push(up.data_typed::<f32>()?.to_vec());
        }
        let probabilities = Probabilities {
            width: width as u32,
            height: height as u32,
            maps,
        };
        Ok((probabilities, run, all))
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
        let joined = match reported.join_gap {
            Some(gap) => join(regions, gap, reported.branch_gap, (width, height))?,
            None => regions,
        };
        found.extend(
            joined
                .into_iter()
                .filter(|f| long_enough(f, reported.min_length)),
        );
    }
    Ok(found)
}

/// Whether a detection's skeleton is at least `min_length` long (any is, without one).
pub fn long_enough(found: &Found, min_length: Option<f64>) -> bool {
    min_length.is_none_or(|min| found.length_px >= min)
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
pub(crate) fn ramp(tile: u32, overlap: u32) -> Vec<f32> {
    let o = overlap.max(1) as f32;
    (0..tile)
        .map(|i| {
            let from_edge = (i.min(tile - 1 - i) as f32 + 0.5) / o;
            from_edge.clamp(0.01, 1.0)
        })
        .collect()
}

/// Reflects an index past either end back into `0..len` (len ≥ 1).
pub(crate) fn mirror(i: i64, len: u32) -> usize {
    let len = i64::from(len);
    if len == 1 {
        return 0;
    }
    let period = 2 * (len - 1);
    let m = i.rem_euclid(period);
    (if m < len { m } else { period - m }) as usize
}

//! The CNN global descriptor of retrieval: one unit vector per photo from an ONNX model
//! (models.toml task `descriptor`; the bundled one is EfficientNet-Lite0 with GeM pooling, see
//! models/MODEL_CARD.md), with rulers painted out first, and one for each of four overlapping
//! windows of the photo (`REGIONS`), each seen at the model's full input size. S_CNN of two
//! photos is the dot product of the wholes; S_zoom the best of window against whole, either
//! way: a close-up that shows a sixth of another photo's area looks like one of its windows,
//! not like all of it.

use std::path::Path;

use opencv::core::{Mat, Size};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use ort::session::Session;
use ort::value::Tensor;

use crate::onnx::Sessions;

/// One session per CPU worker (`Session::run` takes `&mut self`).
pub struct Descriptor {
    sessions: Sessions,
    pub width: u32,
    pub height: u32,
    pub name: String,
}

impl std::fmt::Debug for Descriptor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Descriptor")
            .field("name", &self.name)
            .field("input", &(self.width, self.height))
            .field("sessions", &self.sessions.len())
            .finish()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DescriptorError {
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("onnx runtime: {0}")]
    Ort(#[from] ort::Error),
    #[error("the photo could not be read")]
    Unreadable,
    #[error("the model gave {0} values where a descriptor was expected")]
    Shape(usize),
}

/// Grey that rulers are painted with: the mid level the network sees as nothing in particular.
const MASK_GREY: f32 = 0.5;

/// The windows described besides the whole photo, as (left, top, side) in fractions of the
/// photo's width and height: four of 0.6 of each side, overlapping, covering the photo. Chosen
/// on uav75's real zoomed pairs against nine half-size windows and four quarters
/// (docs/evaluation.md, "Zoomed views"): a 2.5× close-up of a part of DSC00553 ranks 27th from
/// it by the whole photos and 3rd with these, at four more runs of the model.
pub const REGIONS: [(f64, f64, f64); 4] = [
    (0.0, 0.0, 0.6),
    (0.4, 0.0, 0.6),
    (0.0, 0.4, 0.6),
    (0.4, 0.4, 0.6),
];

/// A photo's descriptors: the whole photo's, and its windows' (`REGIONS`, where asked for).
#[derive(Debug, Clone, PartialEq)]
pub struct Described {
    pub whole: Vec<f32>,
    pub regions: Vec<Vec<f32>>,
}

impl Descriptor {
    /// `sessions` of one model, run at `width` × `height`.
    pub fn new(sessions: Vec<Session>, name: &str, (width, height): (u32, u32)) -> Self {
        Self {
            sessions: Sessions::new(sessions),
            width,
            height,
            name: name.to_string(),
        }
    }

    /// The photo's descriptor and, with `regions`, its windows'; `masked(x, y)`
    /// (full-resolution pixels) marks what to paint out. The photo is read once.
    pub fn describe(
        &self,
        photo: &Path,
        masked: impl Fn(f32, f32) -> bool,
        regions: bool,
    ) -> Result<Described, DescriptorError> {
        let path = photo.to_str().ok_or(DescriptorError::Unreadable)?;
        let full = imgcodecs::imread(path, imgcodecs::IMREAD_COLOR)?;
        if full.empty() {
            return Err(DescriptorError::Unreadable);
        }
        let (fw, fh) = (f64::from(full.cols()), f64::from(full.rows()));
        let whole = self.run(&full, (0.0, 0.0, fw, fh), &masked)?;
        let mut out = Vec::new();
        if regions {
            for (left, top, side) in REGIONS {
                let window = (left * fw, top * fh, side * fw, side * fh);
                out.push(self.run(&full, window, &masked)?);
            }
        }
        Ok(Described {
            whole,
            regions: out,
        })
    }

    /// The unit descriptor of one window (x, y, width, height in the photo's pixels).
    fn run(
        &self,
        full: &Mat,
        window: (f64, f64, f64, f64),
        masked: &impl Fn(f32, f32) -> bool,
    ) -> Result<Vec<f32>, DescriptorError> {
        let input = self.input(full, window, masked)?;
        let (w, h) = (self.width as usize, self.height as usize);
        let tensor = Tensor::from_array(([1usize, 3, h, w], input))?;
        let mut session = self.sessions.get();
        let outputs = session.run(ort::inputs![tensor])?;
        let (_, values) = outputs[0].try_extract_tensor::<f32>()?;
        if values.is_empty() || values.len() > 16_384 {
            return Err(DescriptorError::Shape(values.len()));
        }
        let norm = values.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        Ok(values.iter().map(|v| v / norm).collect())
    }

    /// RGB in [0, 1], channels first, the window at the model's input size, rulers painted grey.
    fn input(
        &self,
        full: &Mat,
        (x0, y0, ww, wh): (f64, f64, f64, f64),
        masked: &impl Fn(f32, f32) -> bool,
    ) -> Result<Vec<f32>, DescriptorError> {
        let rect = opencv::core::Rect::new(
            x0.round() as i32,
            y0.round() as i32,
            (ww.round() as i32).clamp(1, full.cols() - x0.round() as i32),
            (wh.round() as i32).clamp(1, full.rows() - y0.round() as i32),
        );
        let part = Mat::roi(full, rect)?;
        let mut small = Mat::default();
        imgproc::resize(
            &part,
            &mut small,
            Size::new(self.width as i32, self.height as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        let (w, h) = (self.width as usize, self.height as usize);
        let bytes = small.data_bytes()?;
        let (sx, sy) = (
            f64::from(rect.width) / w as f64,
            f64::from(rect.height) / h as f64,
        );
        let (ox, oy) = (f64::from(rect.x), f64::from(rect.y));
        let mut out = vec![0f32; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                let at = y * w + x;
                let hidden = masked(
                    (ox + (x as f64 + 0.5) * sx) as f32,
                    (oy + (y as f64 + 0.5) * sy) as f32,
                );
                for c in 0..3 {
                    // OpenCV holds BGR; the model takes RGB.
                    out[c * w * h + at] = if hidden {
                        MASK_GREY
                    } else {
                        f32::from(bytes[at * 3 + (2 - c)]) / 255.0
                    };
                }
            }
        }
        Ok(out)
    }
}

/// Packs a descriptor as little-endian f32 (its row in the index).
pub fn encode(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn decode(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// S_CNN: the dot product of two unit descriptors (None when their lengths differ).
pub fn similarity(a: &[f32], b: &[f32]) -> Option<f64> {
    (a.len() == b.len() && !a.is_empty()).then(|| {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum()
    })
}

/// S_zoom: the best of each of `a`'s windows against `b` whole and `a` whole against each of
/// `b`'s windows (None where neither has windows).
pub fn window_similarity(a: &Described, b: &Described) -> Option<f64> {
    a.regions
        .iter()
        .filter_map(|r| similarity(r, &b.whole))
        .chain(b.regions.iter().filter_map(|r| similarity(&a.whole, r)))
        .reduce(f64::max)
}

/// Packs windows' descriptors one after the other (each as long as the whole's).
pub fn encode_regions(regions: &[Vec<f32>]) -> Vec<u8> {
    regions.iter().flat_map(|r| encode(r)).collect()
}

/// The windows' descriptors of a photo whose whole descriptor has `len` values.
pub fn decode_regions(bytes: &[u8], len: usize) -> Vec<Vec<f32>> {
    if len == 0 {
        return Vec::new();
    }
    decode(bytes)
        .chunks_exact(len)
        .map(<[f32]>::to_vec)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_like_the_other_photo_makes_the_pair_similar() {
        let unit = |v: [f32; 3]| {
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.map(|x| x / n).to_vec()
        };
        let overview = Described {
            whole: unit([1.0, 0.0, 0.0]),
            regions: vec![unit([1.0, 1.0, 0.0]), unit([0.0, 0.2, 1.0])],
        };
        let close_up = Described {
            whole: unit([0.0, 0.25, 1.0]),
            regions: vec![],
        };
        let whole = similarity(&overview.whole, &close_up.whole).unwrap();
        let best = window_similarity(&overview, &close_up).unwrap();
        assert!(whole < 0.01 && best > 0.99, "{whole} {best}");
        assert_eq!(window_similarity(&close_up, &overview), Some(best));
        assert_eq!(window_similarity(&close_up, &close_up), None);
        let packed = encode_regions(&overview.regions);
        assert_eq!(decode_regions(&packed, 3), overview.regions);
        assert!(decode_regions(&packed, 0).is_empty());
    }

    #[test]
    fn encoding_round_trips_and_similarity_is_a_cosine() {
        let v = vec![0.6f32, 0.8, 0.0];
        assert_eq!(decode(&encode(&v)), v);
        assert!((similarity(&v, &v).unwrap() - 1.0).abs() < 1e-6);
        assert!(similarity(&v, &[1.0, 0.0]).is_none());
        assert!(similarity(&v, &[0.0, 0.0, 1.0]).unwrap().abs() < 1e-9);
    }
}

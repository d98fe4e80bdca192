//! The CNN global descriptor of retrieval: one unit vector per photo from an ONNX model
//! (models.toml task `descriptor`; the bundled one is EfficientNet-Lite0 with GeM pooling, see
//! models/MODEL_CARD.md), with rulers painted out first. S_CNN of two photos is their dot product.

use std::path::Path;

use opencv::core::{Mat, Size};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc};
use ort::session::Session;
use ort::value::Tensor;

use super::runtime::Sessions;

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

    /// The photo's descriptor; `masked(x, y)` (full-resolution pixels) marks what to paint out.
    pub fn describe(
        &self,
        photo: &Path,
        masked: impl Fn(f32, f32) -> bool,
    ) -> Result<Vec<f32>, DescriptorError> {
        let input = self.input(photo, masked)?;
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

    /// RGB in [0, 1], channels first, at the model's input size, rulers painted grey.
    fn input(
        &self,
        photo: &Path,
        masked: impl Fn(f32, f32) -> bool,
    ) -> Result<Vec<f32>, DescriptorError> {
        let path = photo.to_str().ok_or(DescriptorError::Unreadable)?;
        let full = imgcodecs::imread(path, imgcodecs::IMREAD_COLOR)?;
        if full.empty() {
            return Err(DescriptorError::Unreadable);
        }
        let (fw, fh) = (full.cols() as f32, full.rows() as f32);
        let mut small = Mat::default();
        imgproc::resize(
            &full,
            &mut small,
            Size::new(self.width as i32, self.height as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        drop(full);
        let (w, h) = (self.width as usize, self.height as usize);
        let bytes = small.data_bytes()?;
        let (sx, sy) = (fw / w as f32, fh / h as f32);
        let mut out = vec![0f32; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                let at = y * w + x;
                let hidden = masked((x as f32 + 0.5) * sx, (y as f32 + 0.5) * sy);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoding_round_trips_and_similarity_is_a_cosine() {
        let v = vec![0.6f32, 0.8, 0.0];
        assert_eq!(decode(&encode(&v)), v);
        assert!((similarity(&v, &v).unwrap() - 1.0).abs() < 1e-6);
        assert!(similarity(&v, &[1.0, 0.0]).is_none());
        assert!(similarity(&v, &[0.0, 0.0, 1.0]).unwrap().abs() < 1e-9);
    }
}

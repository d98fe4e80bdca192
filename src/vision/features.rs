//! RootSIFT keypoints and descriptors (OpenCV SIFT, L1-normalised, square-rooted), computed at a
//! working resolution on the EXIF-oriented photo, and their compact versioned file format.

use std::path::Path;

use opencv::core::{KeyPoint, Mat, Size, Vector};
use opencv::prelude::*;
use opencv::{features2d, imgcodecs, imgproc};

/// One keypoint, in pixels of the full-resolution oriented photo.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub size: f32,
    pub angle: f32,
}

/// The features of one photo. Descriptors are RootSIFT quantised to bytes (×512, clamped).
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Vec<[u8; 128]>,
}

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("the photo could not be read")]
    Unreadable,
    #[error("features file: {0}")]
    Format(String),
}

pub const QUANT: f32 = 512.0;
const MAGIC: &[u8; 8] = b"TRFEAT01";

#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// The photo is shrunk so its long side is at most this before detection.
    pub max_side: u32,
    pub max_features: i32,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            max_side: 2000,
            max_features: 6000,
        }
    }
}

/// Detects and describes; `keep(x, y)` drops keypoints (in full-resolution pixels) it refuses,
/// e.g. those on rulers.
pub fn extract(
    path: &Path,
    settings: Settings,
    keep: impl Fn(f32, f32) -> bool,
) -> Result<Features, FeatureError> {
    let path = path.to_str().ok_or(FeatureError::Unreadable)?;
    let full = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)?;
    if full.empty() {
        return Err(FeatureError::Unreadable);
    }
    let (w, h) = (full.cols(), full.rows());
    let scale = working_scale(w.max(h) as u32, settings.max_side) as f32;
    let work = if scale < 1.0 {
        let mut small = Mat::default();
        let size = Size::new(
            (w as f32 * scale).round() as i32,
            (h as f32 * scale).round() as i32,
        );
        imgproc::resize(&full, &mut small, size, 0.0, 0.0, imgproc::INTER_AREA)?;
        small
    } else {
        full
    };
    let mut sift = features2d::SIFT::create(settings.max_features, 3, 0.04, 10.0, 1.6)?;
    let mut kps = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    sift.detect_and_compute(&work, &opencv::core::no_array(), &mut kps, &mut desc, false)?;
    let mut out = Features {
        width: w as u32,
        height: h as u32,
        keypoints: Vec::new(),
        descriptors: Vec::new(),
    };
    for (i, kp) in kps.iter().enumerate() {
        let (x, y) = (kp.pt().x / scale, kp.pt().y / scale);
        if !keep(x, y) {
            continue;
        }
        let row = desc.at_row::<f32>(i as i32)?;
        out.keypoints.push(Keypoint {
            x,
            y,
            size: kp.size() / scale,
            angle: kp.angle(),
        });
        out.descriptors.push(root_sift(row));
    }
    Ok(out)
}

/// Working pixels per photo pixel: photos with a long side over `max_side` are shrunk to it
/// before SIFT (keypoints are stored back in the photo's pixels).
pub fn working_scale(long_side: u32, max_side: u32) -> f64 {
    if long_side > max_side && long_side > 0 {
        f64::from(max_side) / f64::from(long_side)
    } else {
        1.0
    }
}

fn root_sift(row: &[f32]) -> [u8; 128] {
    let sum: f32 = row.iter().map(|v| v.abs()).sum::<f32>().max(1e-7);
    let mut out = [0u8; 128];
    for (o, v) in out.iter_mut().zip(row) {
        *o = ((v.abs() / sum).sqrt() * QUANT).round().min(255.0) as u8;
    }
    out
}

impl Features {
    /// Descriptors as a float matrix (rows), for FLANN.
    pub fn descriptor_mat(&self) -> Result<Mat, FeatureError> {
        if self.descriptors.is_empty() {
            return Ok(Mat::default());
        }
        let flat: Vec<f32> = self
            .descriptors
            .iter()
            .flat_map(|d| d.iter().map(|&v| f32::from(v) / QUANT))
            .collect();
        let mat = Mat::from_slice(&flat)?;
        Ok(mat.reshape(1, self.descriptors.len() as i32)?.try_clone()?)
    }

    /// `TRFEAT01`, width, height, count, then per keypoint x, y, size, angle (f32 LE) and 128 bytes.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(20 + self.keypoints.len() * 144);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&self.width.to_le_bytes());
        out.extend_from_slice(&self.height.to_le_bytes());
        out.extend_from_slice(&(self.keypoints.len() as u32).to_le_bytes());
        for (k, d) in self.keypoints.iter().zip(&self.descriptors) {
            for v in [k.x, k.y, k.size, k.angle] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(d);
        }
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, FeatureError> {
        let bad = |m: &str| FeatureError::Format(m.to_string());
        if bytes.len() < 20 || &bytes[..8] != MAGIC {
            return Err(bad("not a features file of this version"));
        }
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
        let (width, height, n) = (u32_at(8), u32_at(12), u32_at(16) as usize);
        if bytes.len() != 20 + n * 144 {
            return Err(bad("truncated features file"));
        }
        let mut keypoints = Vec::with_capacity(n);
        let mut descriptors = Vec::with_capacity(n);
        for i in 0..n {
            let at = 20 + i * 144;
            let f = |k: usize| {
                f32::from_le_bytes(
                    bytes[at + 4 * k..at + 4 * k + 4]
                        .try_into()
                        .expect("4 bytes"),
                )
            };
            keypoints.push(Keypoint {
                x: f(0),
                y: f(1),
                size: f(2),
                angle: f(3),
            });
            descriptors.push(bytes[at + 16..at + 144].try_into().expect("128 bytes"));
        }
        Ok(Self {
            width,
            height,
            keypoints,
            descriptors,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_format_round_trips_and_refuses_garbage() {
        let f = Features {
            width: 10,
            height: 20,
            keypoints: vec![Keypoint {
                x: 1.5,
                y: 2.5,
                size: 3.0,
                angle: 90.0,
            }],
            descriptors: vec![[7u8; 128]],
        };
        assert_eq!(Features::decode(&f.encode()).unwrap(), f);
        assert!(Features::decode(b"TRFEAT01short").is_err());
        let mut cut = f.encode();
        cut.pop();
        assert!(Features::decode(&cut).is_err());
    }

    #[test]
    fn root_sift_is_unit_length_in_l2() {
        let row: Vec<f32> = (0..128).map(|i| (i % 7) as f32).collect();
        let d = root_sift(&row);
        let norm: f32 = d
            .iter()
            .map(|&v| (f32::from(v) / QUANT).powi(2))
            .sum::<f32>()
            .sqrt();
        assert!((norm - 1.0).abs() < 0.02, "{norm}");
    }
}

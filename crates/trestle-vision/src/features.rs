//! RootSIFT keypoints and descriptors (OpenCV SIFT, L1-normalised, square-rooted), computed at a
//! working resolution on the EXIF-oriented photo, and their compact versioned file format.

use std::path::Path;

use opencv::core::{KeyPoint, Mat, Size, Vector};
use opencv::prelude::*;
use opencv::{features2d, imgcodecs, imgproc};

use super::geometry::{apply, inverse, mul, seen_in, Mat3};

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
    /// SIFT's contrast threshold: keypoints of weaker contrast are dropped. OpenCV's default
    /// is 0.04; the lower 0.02 keeps the keypoints of dim, washed-out or low-texture photos.
    pub contrast: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            max_side: 2000,
            max_features: 6000,
            contrast: 0.02,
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
    Working::load(path, settings.max_side)?.features(settings, keep)
}

/// A photo in grey at its working resolution, the image SIFT runs on.
pub struct Working {
    image: Mat,
    /// Working pixels per photo pixel.
    scale: f64,
    width: u32,
    height: u32,
}

/// A rectified view must show at least this many working pixels of the other photo.
const MIN_VIEW_PX: i32 = 64;
/// Keypoints this close to the edge of a rectified view describe the black border too.
const VIEW_BORDER_PX: i32 = 6;

impl Working {
    pub fn load(path: &Path, max_side: u32) -> Result<Self, FeatureError> {
        let path = path.to_str().ok_or(FeatureError::Unreadable)?;
        let full = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE)?;
        if full.empty() {
            return Err(FeatureError::Unreadable);
        }
        let (w, h) = (full.cols(), full.rows());
        let scale = working_scale(w.max(h) as u32, max_side);
        let image = if scale < 1.0 {
            let mut small = Mat::default();
            let size = Size::new(
                (f64::from(w) * scale).round() as i32,
                (f64::from(h) * scale).round() as i32,
            );
            imgproc::resize(&full, &mut small, size, 0.0, 0.0, imgproc::INTER_AREA)?;
            small
        } else {
            full
        };
        Ok(Self {
            image,
            scale,
            width: w as u32,
            height: h as u32,
        })
    }

    /// The photo's features (see `extract`).
    pub fn features(
        &self,
        settings: Settings,
        keep: impl Fn(f32, f32) -> bool,
    ) -> Result<Features, FeatureError> {
        let s = self.scale as f32;
        let found = sift(&self.image, &opencv::core::no_array(), settings, |x, y| {
            Some((x / s, y / s))
        })?;
        Ok(self.keeping(found, 1.0 / s, keep))
    }

    /// The photo's features as a camera at photo b would see them: the photo is warped by
    /// `h_ab` (its pixels to b's) into b's frame at b's working resolution, SIFT runs on the
    /// part of b's frame it covers, and the keypoints are mapped back into this photo's pixels.
    /// Descriptors computed from b's viewpoint match b's own under a strong change of
    /// viewpoint or scale, where the photo's own descriptors no longer do. None when `h_ab`
    /// shows less than a sliver of the photo in b's frame.
    pub fn features_seen_from(
        &self,
        h_ab: &Mat3,
        (b_width, b_height): (u32, u32),
        settings: Settings,
        keep: impl Fn(f32, f32) -> bool,
    ) -> Result<Option<Features>, FeatureError> {
        let Some(h_ba) = inverse(h_ab) else {
            return Ok(None);
        };
        let sb = working_scale(b_width.max(b_height), settings.max_side);
        let (wa, ha) = (f64::from(self.width), f64::from(self.height));
        let (wb, hb) = (f64::from(b_width), f64::from(b_height));
        let seen = seen_in(h_ab, (wa, ha), (wb, hb));
        if seen.len() < 3 {
            return Ok(None);
        }
        let bound = |f: fn(f64, f64) -> f64, start: f64, pick: fn(&(f64, f64)) -> f64| {
            seen.iter().map(pick).fold(start, f) * sb
        };
        let x0 = bound(f64::min, f64::INFINITY, |p| p.0).floor().max(0.0);
        let y0 = bound(f64::min, f64::INFINITY, |p| p.1).floor().max(0.0);
        let x1 = bound(f64::max, f64::NEG_INFINITY, |p| p.0)
            .ceil()
            .min(wb * sb);
        let y1 = bound(f64::max, f64::NEG_INFINITY, |p| p.1)
            .ceil()
            .min(hb * sb);
        let size = Size::new((x1 - x0) as i32, (y1 - y0) as i32);
        if size.width < MIN_VIEW_PX || size.height < MIN_VIEW_PX {
            return Ok(None);
        }
        // Working pixels of this photo -> working pixels of the view (b's, shifted by x0, y0).
        let sa = self.scale;
        let to_view = mul(
            &[[sb, 0.0, -x0], [0.0, sb, -y0], [0.0, 0.0, 1.0]],
            &mul(
                h_ab,
                &[[1.0 / sa, 0.0, 0.0], [0.0, 1.0 / sa, 0.0], [0.0, 0.0, 1.0]],
            ),
        );
        let m = Mat::from_slice_2d(&to_view)?;
        let warp = |from: &Mat, interpolation: i32| -> Result<Mat, FeatureError> {
            let mut out = Mat::default();
            imgproc::warp_perspective(
                from,
                &mut out,
                &m,
                size,
                interpolation,
                opencv::core::BORDER_CONSTANT,
                opencv::core::Scalar::all(0.0),
            )?;
            Ok(out)
        };
        let view = warp(&self.image, imgproc::INTER_LINEAR)?;
        let white = Mat::new_rows_cols_with_default(
            self.image.rows(),
            self.image.cols(),
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(255.0),
        )?;
        let covered = warp(&white, imgproc::INTER_NEAREST)?;
        let mut mask = Mat::default();
        let kernel = imgproc::get_structuring_element(
            imgproc::MORPH_RECT,
            Size::new(2 * VIEW_BORDER_PX + 1, 2 * VIEW_BORDER_PX + 1),
            opencv::core::Point::new(-1, -1),
        )?;
        imgproc::erode(
            &covered,
            &mut mask,
            &kernel,
            opencv::core::Point::new(-1, -1),
            1,
            opencv::core::BORDER_CONSTANT,
            opencv::core::Scalar::all(0.0),
        )?;
        let found = sift(&view, &mask, settings, |u, v| {
            let (xb, yb) = ((f64::from(u) + x0) / sb, (f64::from(v) + y0) / sb);
            let (x, y) = apply(&h_ba, xb, yb)?;
            (x >= 0.0 && y >= 0.0 && x < wa && y < ha).then_some((x as f32, y as f32))
        })?;
        // Sizes stay in b's pixels: that is the scale they were described at.
        Ok(Some(self.keeping(found, 1.0 / sb as f32, keep)))
    }

    fn keeping(
        &self,
        found: Vec<(Keypoint, [u8; 128])>,
        size_scale: f32,
        keep: impl Fn(f32, f32) -> bool,
    ) -> Features {
        let mut out = Features {
            width: self.width,
            height: self.height,
            keypoints: Vec::new(),
            descriptors: Vec::new(),
        };
        for (mut k, d) in found {
            if keep(k.x, k.y) {
                k.size *= size_scale;
                out.keypoints.push(k);
                out.descriptors.push(d);
            }
        }
        out
    }
}

/// SIFT on `image` (where `mask` allows) with the given contrast threshold, each keypoint moved
/// by `to_photo` (None drops it); sizes are left in `image`'s pixels.
fn sift(
    image: &Mat,
    mask: &impl opencv::core::ToInputArray,
    settings: Settings,
    to_photo: impl Fn(f32, f32) -> Option<(f32, f32)>,
) -> Result<Vec<(Keypoint, [u8; 128])>, FeatureError> {
    let mut sift =
        features2d::SIFT::create(settings.max_features, 3, settings.contrast, 10.0, 1.6)?;
    let mut kps = Vector::<KeyPoint>::new();
    let mut desc = Mat::default();
    sift.detect_and_compute(image, mask, &mut kps, &mut desc, false)?;
    let mut out = Vec::with_capacity(kps.len());
    for (i, kp) in kps.iter().enumerate() {
        let Some((x, y)) = to_photo(kp.pt().x, kp.pt().y) else {
            continue;
        };
        let row = desc.at_row::<f32>(i as i32)?;
        out.push((
            Keypoint {
                x,
                y,
                size: kp.size(),
                angle: kp.angle(),
            },
            root_sift(row),
        ));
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
    fn a_lower_contrast_threshold_keeps_a_dim_photos_keypoints() {
        use rand::{Rng, SeedableRng};
        // A dim, flat photo: blobs of texture only 30 grey levels deep.
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let coarse: Vec<u8> = (0..40 * 30).map(|_| rng.gen_range(0..30)).collect();
        let photo = image::GrayImage::from_fn(640, 480, |x, y| {
            image::Luma([100 + coarse[(y / 16 * 40 + x / 16) as usize]])
        });
        let photo = image::imageops::blur(&photo, 2.0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("dim.png");
        photo.save(&path).unwrap();
        let count = |contrast: f64| {
            let settings = Settings {
                contrast,
                ..Settings::default()
            };
            extract(&path, settings, |_, _| true)
                .unwrap()
                .keypoints
                .len()
        };
        let (opencv, ours) = (count(0.04), count(Settings::default().contrast));
        assert!(
            ours >= 2 * opencv.max(10),
            "the default contrast threshold kept {ours} keypoints, OpenCV's 0.04 kept {opencv}"
        );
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

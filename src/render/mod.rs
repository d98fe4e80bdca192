//! Pictures for inspectors: a photo with its detections drawn, a chain's occurrences side by
//! side with the keypoint matches that joined them (the paper's Fig. 1), and a verified photo
//! pair with its inliers. Drawn with OpenCV on the CPU pool; callers bound size and time.

pub mod cache;
mod chain_view;
mod draw;
mod overlay;
mod pair_view;
#[cfg(test)]
mod tests;

use std::path::Path;

use draw::*;
use opencv::core::{Mat, Point, Rect, Scalar, Size, Vector, CV_8UC1, CV_8UC3};
use opencv::prelude::*;
use opencv::{core, imgcodecs, imgproc};

use crate::store::matches::PointPair;
pub use chain_view::*;
pub use overlay::*;
pub use pair_view::*;
use trestle_core::chains::Joined;
use trestle_core::coco::Mask;
use trestle_vision::decode;
use trestle_vision::geometry::{apply, Mat3};

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("the photo could not be read: {0}")]
    Photo(String),
}

type Result<T> = std::result::Result<T, RenderError>;

/// Output encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Png,
    Jpeg,
}

impl Encoding {
    pub fn extension(self) -> &'static str {
        match self {
            Encoding::Png => "png",
            Encoding::Jpeg => "jpg",
        }
    }
    pub fn mime(self) -> &'static str {
        match self {
            Encoding::Png => "image/png",
            Encoding::Jpeg => "image/jpeg",
        }
    }
}

/// One detection to draw: its full-photo mask and label.
pub struct Drawn {
    pub class: String,
    pub mask: Mask,
    pub label: String,
}

/// BGR colour of a class: fixed for the known classes, a stable pick from a palette otherwise.
pub fn class_colour(class: &str) -> Scalar {
    match class {
        "crack" => Scalar::new(40.0, 40.0, 235.0, 0.0),
        "corrosion" => Scalar::new(0.0, 140.0, 255.0, 0.0),
        "ruler" | "gauge" => Scalar::new(255.0, 220.0, 0.0, 0.0),
        "planking" => Scalar::new(180.0, 120.0, 200.0, 0.0),
        other => palette(other.bytes().fold(7usize, |h, b| h * 31 + b as usize)),
    }
}

fn palette(i: usize) -> Scalar {
    const P: [(f64, f64, f64); 8] = [
        (75.0, 180.0, 60.0),
        (48.0, 130.0, 245.0),
        (180.0, 30.0, 145.0),
        (240.0, 240.0, 70.0),
        (230.0, 50.0, 240.0),
        (60.0, 245.0, 210.0),
        (0.0, 128.0, 128.0),
        (255.0, 190.0, 220.0),
    ];
    let (b, g, r) = P[i % P.len()];
    Scalar::new(b, g, r, 0.0)
}

/// The upright photo as a BGR matrix, decoded within the pixel cap.
pub fn photo(path: &Path, orientation: Option<u16>, max_pixels: u64) -> Result<Mat> {
    let format = decode::sniff_file(path)
        .map_err(|e| RenderError::Photo(e.to_string()))?
        .ok_or_else(|| RenderError::Photo("unknown format".into()))?;
    let image =
        decode::decode(path, format, max_pixels).map_err(|e| RenderError::Photo(e.to_string()))?;
    let rgb = decode::orient(image, orientation).to_rgb8();
    let (w, h) = (rgb.width() as i32, rgb.height() as i32);
    let mut mat = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0))?;
    mat.data_bytes_mut()?.copy_from_slice(rgb.as_raw());
    let mut bgr = Mat::default();
    imgproc::cvt_color_def(&mat, &mut bgr, imgproc::COLOR_RGB2BGR)?;
    Ok(bgr)
}

/// A uniform scale to `width` (never above the original size).
fn resized(src: &Mat, scale: f64) -> Result<Mat> {
    if (scale - 1.0).abs() < 1e-9 {
        return Ok(src.clone());
    }
    let size = Size::new(
        ((src.cols() as f64 * scale).round() as i32).max(1),
        ((src.rows() as f64 * scale).round() as i32).max(1),
    );
    let mut out = Mat::default();
    let interp = if scale < 1.0 {
        imgproc::INTER_AREA
    } else {
        imgproc::INTER_LINEAR
    };
    imgproc::resize(src, &mut out, size, 0.0, 0.0, interp)?;
    Ok(out)
}

/// Shrinks a finished picture to `width` if it is wider (chain and pair views).
pub fn fit_width(picture: Mat, width: Option<u32>) -> Result<Mat> {
    match width {
        Some(w) if (w as i32) < picture.cols() => {
            resized(&picture, f64::from(w) / picture.cols() as f64)
        }
        _ => Ok(picture),
    }
}

pub fn encode(picture: &Mat, encoding: Encoding) -> Result<Vec<u8>> {
    let mut out = Vector::<u8>::new();
    let params: Vector<i32> = match encoding {
        Encoding::Png => Vector::from_slice(&[imgcodecs::IMWRITE_PNG_COMPRESSION, 3]),
        Encoding::Jpeg => Vector::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 88]),
    };
    imgcodecs::imencode(
        &format!(".{}", encoding.extension()),
        picture,
        &mut out,
        &params,
    )?;
    Ok(out.to_vec())
}

//! Photos of the wall: perspective warp with bilinear sampling, then what a real camera adds
//! (exposure, white balance, shadow, motion blur, noise, JPEG); and the truth masks.

use image::RgbImage;
use rand::rngs::StdRng;
use rand::Rng;

use std::collections::HashMap;

use super::camera::Camera;
use super::source::Composite;
use super::surface::segment_distance;
use trestle_core::coco::Mask;
use trestle_vision::geometry::{apply, Mat3};

#[derive(Debug, Clone)]
pub struct Effects {
    pub gain: f32,
    pub white_balance: [f32; 3],
    pub noise_sigma: f32,
    /// Horizontal motion blur, pixels.
    pub blur: u32,
    /// A soft shadow: a half-plane `a·x + b·y > c` in photo pixels, darkened by `factor`.
    pub shadow: Option<([f32; 3], f32)>,
    pub jpeg_quality: u8,
}

pub fn photo(surface: &RgbImage, camera: &Camera, fx: &Effects, rng: &mut StdRng) -> RgbImage {
    let h = camera.photo_to_surface();
    let (w, ht) = (camera.width, camera.height);
    let (sw, sh) = (surface.width() as f64, surface.height() as f64);
    let mut out = RgbImage::new(w, ht);
    let src = surface.as_raw();
    let stride = surface.width() as usize * 3;
    for y in 0..ht {
        for x in 0..w {
            let mut rgb = [60.0f32, 62.0, 66.0];
            if let Some((sx, sy)) = apply(&h, f64::from(x) + 0.5, f64::from(y) + 0.5) {
                let (sx, sy) = (sx - 0.5, sy - 0.5);
                if sx >= 0.0 && sy >= 0.0 && sx < sw - 1.0 && sy < sh - 1.0 {
                    let (x0, y0) = (sx as usize, sy as usize);
                    let (tx, ty) = ((sx - x0 as f64) as f32, (sy - y0 as f64) as f32);
                    let i = y0 * stride + x0 * 3;
                    for (c, out) in rgb.iter_mut().enumerate() {
                        let a = f32::from(src[i + c]);
                        let b = f32::from(src[i + 3 + c]);
                        let cc = f32::from(src[i + stride + c]);
                        let d = f32::from(src[i + stride + 3 + c]);
                        *out = (a + (b - a) * tx) * (1.0 - ty) + (cc + (d - cc) * tx) * ty;
                    }
                }
            }
            out.put_pixel(x, y, image::Rgb([rgb[0] as u8, rgb[1] as u8, rgb[2] as u8]));
        }
    }
    if fx.blur > 1 {
        out = motion_blur(&out, fx.blur);
    }
    for (x, y, px) in out.enumerate_pixels_mut() {
        let mut factor = fx.gain;
        if let Some(([a, b, c], dark)) = fx.shadow {
            let s = a * x as f32 + b * y as f32 - c;
            let t = (s / 40.0).clamp(0.0, 1.0);
            factor *= 1.0 - t * (1.0 - dark);
        }
        for (ch, v) in px.0.iter_mut().enumerate() {
            let noise: f32 = if fx.noise_sigma > 0.0 {
                gaussian(rng) * fx.noise_sigma
            } else {
                0.0
            };
            *v = (f32::from(*v) * factor * fx.white_balance[ch] + noise).clamp(0.0, 255.0) as u8;
        }
    }
    out
}

fn gaussian(rng: &mut StdRng) -> f32 {
    // Sum of uniforms: cheap and close enough to a normal for sensor noise.
    (0..4).map(|_| rng.gen::<f32>()).sum::<f32>() * 1.732 - 3.464
}

fn motion_blur(img: &RgbImage, len: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    let mut out = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0u32; 3];
            let mut n = 0;
            for k in 0..len {
                let xx = (x + k).saturating_sub(len / 2).min(w - 1);
                let p = img.get_pixel(xx, y);
                for (a, v) in acc.iter_mut().zip(p.0) {
                    *a += u32::from(v);
                }
                n += 1;
            }
            out.put_pixel(
                x,
                y,
                image::Rgb([(acc[0] / n) as u8, (acc[1] / n) as u8, (acc[2] / n) as u8]),
            );
        }
    }
    out
}

/// The mask of a crack path in the photo, its width scaled by the local magnification.
pub fn crack_mask(points: &[(f64, f64)], width: f64, to_photo: &Mat3, w: u32, h: u32) -> Mask {
    let mut mask = Mask {
        width: w,
        height: h,
        data: vec![0; (w * h) as usize],
    };
    let projected: Vec<Option<(f64, f64)>> =
        points.iter().map(|&(x, y)| apply(to_photo, x, y)).collect();
    for (i, seg) in projected.windows(2).enumerate() {
        let (Some(a), Some(b)) = (seg[0], seg[1]) else {
            continue;
        };
        // Local scale: how long 1 surface pixel along the path's normal is in the photo.
        let (p, q) = (points[i], points[i + 1]);
        let (dx, dy) = (q.0 - p.0, q.1 - p.1);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let (nx, ny) = (-dy / len, dx / len);
        let scale = match (
            apply(to_photo, p.0 + nx, p.1 + ny),
            apply(to_photo, p.0, p.1),
        ) {
            (Some(n1), Some(n0)) => ((n1.0 - n0.0).powi(2) + (n1.1 - n0.1).powi(2)).sqrt(),
            _ => 1.0,
        };
        let half = (width * scale / 2.0).max(0.5);
        let x0 = (a.0.min(b.0) - half - 1.0).floor().max(0.0) as i64;
        let x1 = (a.0.max(b.0) + half + 1.0).ceil().min(f64::from(w) - 1.0) as i64;
        let y0 = (a.1.min(b.1) - half - 1.0).floor().max(0.0) as i64;
        let y1 = (a.1.max(b.1) + half + 1.0).ceil().min(f64::from(h) - 1.0) as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                if segment_distance((x as f64 + 0.5, y as f64 + 0.5), a, b) <= half {
                    mask.set(x as u32, y as u32);
                }
            }
        }
    }
    mask
}

/// The masks of the composite's cracks in the photo (nearest surface pixel), by label.
pub fn label_masks(composite: &Composite, camera: &Camera) -> HashMap<u16, Mask> {
    let h = camera.photo_to_surface();
    let (w, ht) = (camera.width, camera.height);
    let (sw, sh) = composite.image.dimensions();
    let mut masks: HashMap<u16, Mask> = HashMap::new();
    for y in 0..ht {
        for x in 0..w {
            let Some((sx, sy)) = apply(&h, f64::from(x) + 0.5, f64::from(y) + 0.5) else {
                continue;
            };
            if sx < 0.0 || sy < 0.0 || sx >= f64::from(sw) || sy >= f64::from(sh) {
                continue;
            }
            let label = composite.label(sx as u32, sy as u32);
            if label != 0 {
                masks
                    .entry(label)
                    .or_insert_with(|| Mask {
                        width: w,
                        height: ht,
                        data: vec![0; (w * ht) as usize],
                    })
                    .set(x, y);
            }
        }
    }
    masks
}

pub fn polygon_mask(corners: &[(f64, f64)], to_photo: &Mat3, w: u32, h: u32) -> Option<Mask> {
    let flat: Option<Vec<f64>> = corners
        .iter()
        .map(|&(x, y)| apply(to_photo, x, y))
        .collect::<Option<Vec<_>>>()
        .map(|pts| pts.into_iter().flat_map(|(x, y)| [x, y]).collect());
    Mask::from_polygons(w, h, &[flat?]).ok()
}

/// A photo of `surface` from `camera` with light noise and no other effect, written as a JPEG
/// to `path`: the test photo of the matching and pairing tests.
pub fn shoot(surface: &RgbImage, camera: &Camera, path: &std::path::Path) {
    use rand::SeedableRng;
    let fx = Effects {
        gain: 1.0,
        white_balance: [1.0; 3],
        noise_sigma: 2.0,
        blur: 0,
        shadow: None,
        jpeg_quality: 92,
    };
    let img = photo(surface, camera, &fx, &mut StdRng::seed_from_u64(1));
    std::fs::write(path, encode_jpeg(&img, 92)).expect("the test photo is written");
}

pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(img)
        .expect("encoding to memory does not fail");
    out.into_inner()
}

/// Inserts an EXIF segment (capture time, GPS, camera) after the JPEG's SOI marker.
pub fn with_exif(jpeg: &[u8], captured: &str, lat: f64, lon: f64, alt: f64) -> Vec<u8> {
    use exif::{Field, In, Rational, Tag, Value};
    let ascii = |s: &str| Value::Ascii(vec![s.as_bytes().to_vec()]);
    let dms = |v: f64| {
        let v = v.abs();
        let d = v.floor();
        let m = ((v - d) * 60.0).floor();
        let s = ((v - d) * 60.0 - m) * 60.0;
        Value::Rational(vec![
            Rational::from((d as u32, 1)),
            Rational::from((m as u32, 1)),
            Rational::from(((s * 10000.0) as u32, 10000)),
        ])
    };
    let fields = [
        Field {
            tag: Tag::Make,
            ifd_num: In::PRIMARY,
            value: ascii("Trestle"),
        },
        Field {
            tag: Tag::Model,
            ifd_num: In::PRIMARY,
            value: ascii("simulator"),
        },
        Field {
            tag: Tag::DateTimeOriginal,
            ifd_num: In::PRIMARY,
            value: ascii(captured),
        },
        Field {
            tag: Tag::GPSLatitudeRef,
            ifd_num: In::PRIMARY,
            value: ascii(if lat >= 0.0 { "N" } else { "S" }),
        },
        Field {
            tag: Tag::GPSLatitude,
            ifd_num: In::PRIMARY,
            value: dms(lat),
        },
        Field {
            tag: Tag::GPSLongitudeRef,
            ifd_num: In::PRIMARY,
            value: ascii(if lon >= 0.0 { "E" } else { "W" }),
        },
        Field {
            tag: Tag::GPSLongitude,
            ifd_num: In::PRIMARY,
            value: dms(lon),
        },
        Field {
            tag: Tag::GPSAltitudeRef,
            ifd_num: In::PRIMARY,
            value: Value::Byte(vec![0]),
        },
        Field {
            tag: Tag::GPSAltitude,
            ifd_num: In::PRIMARY,
            value: Value::Rational(vec![Rational::from(((alt.max(0.0) * 100.0) as u32, 100))]),
        },
    ];
    let mut writer = exif::experimental::Writer::new();
    for f in &fields {
        writer.push_field(f);
    }
    let mut tiff = std::io::Cursor::new(Vec::new());
    if writer.write(&mut tiff, false).is_err() {
        return jpeg.to_vec();
    }
    insert_exif(jpeg, &tiff.into_inner())
}

/// Puts an EXIF (APP1) segment holding `tiff` right after the JPEG's SOI marker.
pub fn insert_exif(jpeg: &[u8], tiff: &[u8]) -> Vec<u8> {
    let mut out = jpeg[..2].to_vec();
    out.extend_from_slice(&[0xFF, 0xE1]);
    out.extend_from_slice(&((2 + 6 + tiff.len()) as u16).to_be_bytes());
    out.extend_from_slice(b"Exif\0\0");
    out.extend_from_slice(tiff);
    out.extend_from_slice(&jpeg[2..]);
    out
}

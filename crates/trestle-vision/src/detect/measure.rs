//! Crack measurements of a mask: length along its skeleton and mean width.

use super::*;

/// One detection from its mask, cropped to `[x0, y0, w, h]` of a photo of `size`.
pub(crate) fn measure(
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
pub(crate) fn padded(crop: &[u8], w: u32, h: u32) -> Vec<u8> {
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
pub(crate) fn skeleton(crop: &[u8], w: u32, h: u32) -> (Vec<u8>, usize, usize) {
    let (pw, ph) = (w as usize + 2, h as usize + 2);
    (thin(padded(crop, w, h), pw, ph), pw, ph)
}

/// Zhang-Suen thinning of a 0/1 image whose border is 0.
pub(crate) fn thin(mut img: Vec<u8>, w: usize, h: usize) -> Vec<u8> {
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

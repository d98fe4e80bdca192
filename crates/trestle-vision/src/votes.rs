//! Defect votes: a verified keypoint match whose two ends fall inside same-class detections
//! votes for that detection pair; where a homography explains the photo pair, the masks must
//! also agree once one is warped into the other.

use std::collections::HashMap;

use super::features::Features;
use super::geometry::{apply, Mat3};
use trestle_core::coco::{Mask, MaskCrop};

/// One detection, ready for voting: its dilated mask and its full mask.
pub struct Region {
    pub id: i64,
    pub class: String,
    pub dilated: MaskCrop,
    pub mask: Mask,
    /// The mask's bounding box, x, y, w, h.
    pub bbox: [u32; 4],
}

impl Region {
    pub fn new(id: i64, class: String, mask: Mask, dilate_px: i64) -> Option<Self> {
        let bbox = mask.bbox()?;
        Some(Self {
            id,
            class,
            dilated: MaskCrop::dilated_in(&mask, bbox, dilate_px),
            bbox,
            mask,
        })
    }
}

/// The inlier matches (index in a, index in b) that vote for each (detection in a, detection
/// in b); the number of votes is their count.
pub fn votes(
    a: &Features,
    b: &Features,
    inliers: &[(usize, usize)],
    regions_a: &[Region],
    regions_b: &[Region],
) -> HashMap<(i64, i64), Vec<(usize, usize)>> {
    let mut out = HashMap::new();
    for &(i, j) in inliers {
        let (ka, kb) = (a.keypoints[i], b.keypoints[j]);
        for ra in regions_a
            .iter()
            .filter(|r| r.dilated.contains(f64::from(ka.x), f64::from(ka.y)))
        {
            for rb in regions_b.iter().filter(|r| {
                r.class == ra.class && r.dilated.contains(f64::from(kb.x), f64::from(kb.y))
            }) {
                out.entry((ra.id, rb.id))
                    .or_insert_with(Vec::new)
                    .push((i, j));
            }
        }
    }
    out
}

/// Of the mask pixels of `a` that land inside photo b under `h`, the fraction that fall on
/// b's dilated mask. None when too little of `a` lands in b to judge. The pixels are sampled
/// on a grid of the whole photo (about 4000 of them), read inside the mask's box only.
pub fn agreement(h: &Mat3, a: &Region, b: &Region, width_b: u32, height_b: u32) -> Option<f64> {
    let (mut inside, mut hits) = (0usize, 0usize);
    let m = &a.mask;
    let step = ((m.area() as f64 / 4000.0).sqrt().floor() as usize).max(1);
    let [bx, by, bw, bh] = a.bbox;
    let first = |v: u32| (v as usize).div_ceil(step) * step;
    for y in (first(by)..(by + bh) as usize).step_by(step) {
        for x in (first(bx)..(bx + bw) as usize).step_by(step) {
            let (x, y) = (x as u32, y as u32);
            if !m.get(x, y) {
                continue;
            }
            let Some((u, v)) = apply(h, f64::from(x) + 0.5, f64::from(y) + 0.5) else {
                continue;
            };
            if u < 0.0 || v < 0.0 || u >= f64::from(width_b) || v >= f64::from(height_b) {
                continue;
            }
            inside += 1;
            hits += usize::from(b.dilated.contains(u, v));
        }
    }
    (inside >= 10).then(|| hits as f64 / inside as f64)
}

/// Whether `a`'s box, carried by `h`, meets `b`'s dilated box: the pairs worth an
/// [`agreement`] when no keypoint voted for them.
pub fn boxes_meet(h: &Mat3, a: &Region, b: &Region) -> bool {
    let [x, y, w, hh] = a.bbox.map(f64::from);
    let corners = [(x, y), (x + w, y), (x, y + hh), (x + w, y + hh)];
    let mut landed = corners.iter().filter_map(|&(cx, cy)| apply(h, cx, cy));
    let Some((u0, v0)) = landed.next() else {
        return false;
    };
    let (mut lo, mut hi) = ((u0, v0), (u0, v0));
    for (u, v) in landed {
        lo = (lo.0.min(u), lo.1.min(v));
        hi = (hi.0.max(u), hi.1.max(v));
    }
    let d = &b.dilated;
    let (bx0, by0) = (d.x0 as f64, d.y0 as f64);
    let (bx1, by1) = (bx0 + d.w as f64, by0 + d.h as f64);
    lo.0 < bx1 && hi.0 > bx0 && lo.1 < by1 && hi.1 > by0
}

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
}

impl Region {
    pub fn new(id: i64, class: String, mask: Mask, dilate_px: i64) -> Option<Self> {
        Some(Self {
            id,
            class,
            dilated: MaskCrop::dilated(&mask, dilate_px)?,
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
/// b's dilated mask. None when too little of `a` lands in b to judge.
pub fn agreement(h: &Mat3, a: &Region, b: &Region, width_b: u32, height_b: u32) -> Option<f64> {
    let (mut inside, mut hits) = (0usize, 0usize);
    let m = &a.mask;
    let step = ((m.area() as f64 / 4000.0).sqrt().floor() as usize).max(1);
    for y in (0..m.height).step_by(step) {
        for x in (0..m.width).step_by(step) {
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

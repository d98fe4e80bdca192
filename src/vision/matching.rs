//! Pairwise matching: FLANN nearest neighbours with the ratio test and a mutual check, then
//! geometric verification with OpenCV's USAC MAGSAC, homography and fundamental matrix,
//! keeping the better model.

use opencv::core::{DMatch, Mat, Point2f, Vector};
use opencv::prelude::*;
use opencv::{calib3d, features2d};

use super::features::{FeatureError, Features};
use super::geometry::Mat3;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Model {
    Homography,
    Fundamental,
}

#[derive(Debug, Clone)]
pub struct Verified {
    pub model: Model,
    /// a -> b, when the homography was kept.
    pub homography: Option<Mat3>,
    /// Inlier matches (index in a, index in b).
    pub inliers: Vec<(usize, usize)>,
    /// Tentative matches before verification.
    pub tentative: usize,
}

#[derive(Debug, Clone, Copy)]
pub struct MatchSettings {
    pub ratio: f32,
    pub homography_px: f64,
    pub fundamental_px: f64,
    pub min_inliers: usize,
}

impl Default for MatchSettings {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            homography_px: 4.0,
            fundamental_px: 2.0,
            min_inliers: 15,
        }
    }
}

/// A FLANN index over one photo's descriptors, reused against every candidate.
pub struct Index {
    matcher: features2d::FlannBasedMatcher,
    len: usize,
}

impl Index {
    pub fn new(features: &Features) -> Result<Self, FeatureError> {
        let mut matcher = features2d::FlannBasedMatcher::new_def()?;
        if features.descriptors.len() >= 2 {
            let mut train = Vector::<Mat>::new();
            train.push(features.descriptor_mat()?);
            features2d::FlannBasedMatcherTrait::add(&mut matcher, &train)?;
            features2d::FlannBasedMatcherTrait::train(&mut matcher)?;
        }
        Ok(Self {
            matcher,
            len: features.descriptors.len(),
        })
    }

    /// For each query descriptor: (index here, ratio-test pass).
    fn nearest(&mut self, query: &Mat, ratio: f32) -> Result<Vec<Option<usize>>, FeatureError> {
        let mut out = vec![None; query.rows() as usize];
        if self.len < 2 || query.rows() == 0 {
            return Ok(out);
        }
        let mut knn = Vector::<Vector<DMatch>>::new();
        self.matcher
            .knn_match(query, &mut knn, 2, &opencv::core::no_array(), false)?;
        for m in knn.iter() {
            if m.len() < 2 {
                continue;
            }
            let (best, second) = (m.get(0)?, m.get(1)?);
            if best.distance < ratio * second.distance {
                out[best.query_idx as usize] = Some(best.train_idx as usize);
            }
        }
        Ok(out)
    }
}

/// Ratio-test matches that are also each other's nearest neighbour.
pub fn mutual_matches(
    a: &Features,
    index_a: &mut Index,
    b: &Features,
    index_b: &mut Index,
    ratio: f32,
) -> Result<Vec<(usize, usize)>, FeatureError> {
    let a_to_b = index_b.nearest(&a.descriptor_mat()?, ratio)?;
    // The check back from b needs only the descriptors of b that some descriptor of a chose.
    let mut chosen: Vec<usize> = a_to_b.iter().flatten().copied().collect();
    chosen.sort_unstable();
    chosen.dedup();
    if chosen.is_empty() {
        return Ok(vec![]);
    }
    let subset = Features {
        width: b.width,
        height: b.height,
        keypoints: vec![],
        descriptors: chosen.iter().map(|&j| b.descriptors[j]).collect(),
    };
    let back = index_a.nearest(&subset.descriptor_mat()?, ratio)?;
    let b_to_a: std::collections::HashMap<usize, usize> = chosen
        .iter()
        .zip(back)
        .filter_map(|(&j, i)| i.map(|i| (j, i)))
        .collect();
    Ok(a_to_b
        .iter()
        .enumerate()
        .filter_map(|(i, j)| j.filter(|j| b_to_a.get(j) == Some(&i)).map(|j| (i, j)))
        .collect())
}

fn points(f: &Features, idx: impl Iterator<Item = usize>) -> Vector<Point2f> {
    idx.map(|i| Point2f::new(f.keypoints[i].x, f.keypoints[i].y))
        .collect()
}

fn inliers_of(mask: &Mat, matches: &[(usize, usize)]) -> Result<Vec<(usize, usize)>, FeatureError> {
    if mask.empty() {
        return Ok(vec![]);
    }
    let flags = mask.data_typed::<u8>()?;
    Ok(matches
        .iter()
        .zip(flags)
        .filter(|(_, &f)| f != 0)
        .map(|(m, _)| *m)
        .collect())
}

/// Verifies tentative matches; None when neither model gathers `min_inliers`.
pub fn verify(
    a: &Features,
    b: &Features,
    matches: &[(usize, usize)],
    s: &MatchSettings,
) -> Result<Option<Verified>, FeatureError> {
    if matches.len() < s.min_inliers.max(8) {
        return Ok(None);
    }
    let pa = points(a, matches.iter().map(|m| m.0));
    let pb = points(b, matches.iter().map(|m| m.1));
    let mut h_mask = Mat::default();
    let h = calib3d::find_homography_ext(
        &pa,
        &pb,
        calib3d::USAC_MAGSAC,
        s.homography_px,
        &mut h_mask,
        10_000,
        0.999,
    )?;
    let h_inliers = if h.empty() {
        vec![]
    } else {
        inliers_of(&h_mask, matches)?
    };
    let mut f_mask = Mat::default();
    let f = calib3d::find_fundamental_mat(
        &pa,
        &pb,
        calib3d::USAC_MAGSAC,
        s.fundamental_px,
        0.999,
        10_000,
        &mut f_mask,
    )?;
    let f_inliers = if f.empty() || f.rows() != 3 {
        vec![]
    } else {
        inliers_of(&f_mask, matches)?
    };
    // A plane (a wall, a deck) is explained by a homography; prefer it unless F explains far more.
    let use_h = !h_inliers.is_empty() && h_inliers.len() * 4 >= f_inliers.len() * 3;
    let (model, inliers) = if use_h {
        (Model::Homography, h_inliers)
    } else {
        (Model::Fundamental, f_inliers)
    };
    if inliers.len() < s.min_inliers {
        return Ok(None);
    }
    let homography = if use_h {
        let mut m = [[0.0; 3]; 3];
        for (r, row) in m.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = *h.at_2d::<f64>(r as i32, c as i32)?;
            }
        }
        Some(m)
    } else {
        None
    };
    Ok(Some(Verified {
        model,
        homography,
        inliers,
        tentative: matches.len(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulate::camera::{Camera, View};
    use crate::simulate::render::{self, Effects};
    use crate::simulate::surface::Scene;
    use crate::vision::features::{extract, Settings};
    use crate::vision::geometry::{apply, mul};
    use rand::SeedableRng;

    fn shoot(
        scene_img: &image::RgbImage,
        cam: &Camera,
        dir: &std::path::Path,
        name: &str,
    ) -> std::path::PathBuf {
        let fx = Effects {
            gain: 1.0,
            white_balance: [1.0; 3],
            noise_sigma: 2.0,
            blur: 0,
            shadow: None,
            jpeg_quality: 92,
        };
        let img = render::photo(
            scene_img,
            cam,
            &fx,
            &mut rand::rngs::StdRng::seed_from_u64(1),
        );
        let path = dir.join(name);
        std::fs::write(&path, render::encode_jpeg(&img, 92)).unwrap();
        path
    }

    #[test]
    fn recovers_a_known_homography_and_rejects_unrelated_views() {
        let dir = tempfile::tempdir().unwrap();
        let scene = Scene::generate(3000, 2000, 4, 1, 11);
        let wall = scene.render(0);
        let view = |x: f64, tilt: f64, roll: f64| View {
            target: (x, 1000.0),
            distance: 1200.0,
            tilt,
            azimuth: 0.4,
            roll,
        };
        let a = Camera::look_at(800, 600, 1000.0, view(1000.0, 0.0, 0.0));
        let b = Camera::look_at(800, 600, 1000.0, view(1300.0, 0.5, 0.3));
        let far = Camera::look_at(800, 600, 1000.0, view(2400.0, 0.0, 0.0));
        let (pa, pb, pf) = (
            shoot(&wall, &a, dir.path(), "a.jpg"),
            shoot(&wall, &b, dir.path(), "b.jpg"),
            shoot(&wall, &far, dir.path(), "f.jpg"),
        );
        let s = Settings::default();
        let (fa, fb, ff) = (
            extract(&pa, s, |_, _| true).unwrap(),
            extract(&pb, s, |_, _| true).unwrap(),
            extract(&pf, s, |_, _| true).unwrap(),
        );
        assert!(fa.keypoints.len() > 300, "{} keypoints", fa.keypoints.len());
        let (mut ia, mut ib, mut i_f) = (
            Index::new(&fa).unwrap(),
            Index::new(&fb).unwrap(),
            Index::new(&ff).unwrap(),
        );
        let settings = MatchSettings::default();

        let m = mutual_matches(&fa, &mut ia, &fb, &mut ib, settings.ratio).unwrap();
        let v = verify(&fa, &fb, &m, &settings)
            .unwrap()
            .expect("overlapping views verify");
        assert_eq!(v.model, Model::Homography);
        let h = v.homography.unwrap();
        let truth = mul(&b.surface_to_photo(), &a.photo_to_surface());
        let mut worst: f64 = 0.0;
        for (x, y) in [
            (200.0, 150.0),
            (600.0, 150.0),
            (400.0, 300.0),
            (200.0, 450.0),
            (600.0, 450.0),
        ] {
            let (ex, ey) = apply(&truth, x, y).unwrap();
            let (gx, gy) = apply(&h, x, y).unwrap();
            worst = worst.max(((ex - gx).powi(2) + (ey - gy).powi(2)).sqrt());
        }
        assert!(
            worst < 3.0,
            "the estimated homography is off by {worst:.2} px"
        );

        let m = mutual_matches(&fa, &mut ia, &ff, &mut i_f, settings.ratio).unwrap();
        assert!(
            verify(&fa, &ff, &m, &settings).unwrap().is_none(),
            "views of different parts of the wall do not verify"
        );
    }
}

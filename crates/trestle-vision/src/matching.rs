//! Pairwise matching: FLANN nearest neighbours (randomised k-d trees, a configurable search
//! effort) with the ratio test and a mutual check, then geometric verification with OpenCV's
//! USAC MAGSAC, homography and fundamental matrix, keeping the better model. Guided matching
//! looks for a keypoint's match only near where a predicted homography puts it.

use opencv::core::{DMatch, Mat, Point2f, Ptr, Vector};
use opencv::prelude::*;
use opencv::{calib3d, features2d, flann};

use super::features::{FeatureError, Features};
use super::geometry::{apply, Mat3};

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
    /// Leaves of the k-d trees FLANN examines per query descriptor: more finds the true
    /// nearest neighbour more often (the ratio test needs the true first and second).
    pub checks: i32,
}

/// Randomised k-d trees per index (OpenCV's default).
const TREES: i32 = 4;

impl Default for MatchSettings {
    fn default() -> Self {
        Self {
            ratio: 0.8,
            checks: 32,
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
    /// `checks`: the search effort (see `MatchSettings::checks`).
    pub fn new(features: &Features, checks: i32) -> Result<Self, FeatureError> {
        let trees: Ptr<flann::IndexParams> = Ptr::new(flann::KDTreeIndexParams::new(TREES)?).into();
        let search = Ptr::new(flann::SearchParams::new_1(checks.max(1), 0.0, true)?);
        let mut matcher = features2d::FlannBasedMatcher::new(&trees, &search)?;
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

/// Keypoints bucketed on a square grid, to find those near a point.
struct Grid {
    cell: f64,
    cells: std::collections::HashMap<(i64, i64), Vec<usize>>,
}

impl Grid {
    fn new(points: impl Iterator<Item = (usize, (f64, f64))>, cell: f64) -> Self {
        let mut cells: std::collections::HashMap<(i64, i64), Vec<usize>> = Default::default();
        for (i, (x, y)) in points {
            cells
                .entry(((x / cell).floor() as i64, (y / cell).floor() as i64))
                .or_default()
                .push(i);
        }
        Self { cell, cells }
    }

    /// Every point bucketed within one cell of (x, y): a superset of those within `cell`.
    fn near(&self, (x, y): (f64, f64)) -> impl Iterator<Item = usize> + '_ {
        let (cx, cy) = (
            (x / self.cell).floor() as i64,
            (y / self.cell).floor() as i64,
        );
        (cx - 1..=cx + 1)
            .flat_map(move |i| (cy - 1..=cy + 1).map(move |j| (i, j)))
            .filter_map(|k| self.cells.get(&k))
            .flatten()
            .copied()
    }
}

fn distance2(a: &[u8; 128], b: &[u8; 128]) -> u32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = i32::from(x) - i32::from(y);
            (d * d) as u32
        })
        .sum()
}

/// The nearest of `candidates` to `query` by descriptor, where it passes the ratio test
/// against the second nearest (both needed: a lone candidate proves nothing).
fn nearest_among(
    query: &[u8; 128],
    candidates: impl Iterator<Item = usize>,
    descriptors: &[[u8; 128]],
    ratio: f32,
) -> Option<usize> {
    let (mut best, mut second) = ((u32::MAX, usize::MAX), u32::MAX);
    for j in candidates {
        let d = distance2(query, &descriptors[j]);
        if d < best.0 {
            second = best.0;
            best = (d, j);
        } else if d < second {
            second = d;
        }
    }
    let r2 = f64::from(ratio) * f64::from(ratio);
    (second != u32::MAX && f64::from(best.0) < r2 * f64::from(second)).then_some(best.1)
}

/// Guided matching. Where a homography `h` (photo a to photo b, e.g. predicted through the
/// verified photos between them) says where each keypoint of a lands in b, its nearest and
/// second-nearest descriptors are looked for only among b's keypoints within `radius_px` of
/// that place, and back from b among a's keypoints predicted within `radius_px`. The ratio
/// test and the mutual check then compare a keypoint with its neighbourhood instead of the
/// whole photo: repeated texture elsewhere no longer masks a true match, and a strong change of
/// view, which leaves true matches less distinct, still passes. The radius must exceed the
/// prediction's error; the matches still go through `verify`, which re-estimates the geometry.
pub fn guided_matches(
    a: &Features,
    b: &Features,
    h: &Mat3,
    radius_px: f64,
    ratio: f32,
) -> Vec<(usize, usize)> {
    if !(radius_px.is_finite() && radius_px > 0.0) {
        return vec![];
    }
    let radius2 = radius_px * radius_px;
    let mapped: Vec<Option<(f64, f64)>> = a
        .keypoints
        .iter()
        .map(|k| apply(h, f64::from(k.x), f64::from(k.y)))
        .map(|p| p.filter(|(x, y)| x.abs() < 1e7 && y.abs() < 1e7))
        .collect();
    let at_b = |j: usize| (f64::from(b.keypoints[j].x), f64::from(b.keypoints[j].y));
    let close = |p: (f64, f64), q: (f64, f64)| (p.0 - q.0).powi(2) + (p.1 - q.1).powi(2) <= radius2;
    let grid_b = Grid::new((0..b.keypoints.len()).map(|j| (j, at_b(j))), radius_px);
    let grid_a = Grid::new(
        mapped
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|p| (i, p))),
        radius_px,
    );
    let mut out = Vec::new();
    for (i, p) in mapped.iter().enumerate() {
        let Some(p) = *p else { continue };
        let near_b = grid_b.near(p).filter(|&j| close(p, at_b(j)));
        let Some(j) = nearest_among(&a.descriptors[i], near_b, &b.descriptors, ratio) else {
            continue;
        };
        let q = at_b(j);
        let near_a = grid_a
            .near(q)
            .filter(|&k| mapped[k].is_some_and(|m| close(m, q)));
        if nearest_among(&b.descriptors[j], near_a, &a.descriptors, ratio) == Some(i) {
            out.push((i, j));
        }
    }
    out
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
    use rand::SeedableRng;

    fn descriptors(n: usize, rng: &mut impl rand::Rng) -> Features {
        Features {
            width: 1,
            height: 1,
            keypoints: vec![],
            descriptors: (0..n).map(|_| std::array::from_fn(|_| rng.gen())).collect(),
        }
    }

    /// The exact nearest neighbour of each query, by brute force.
    fn exact_nearest(query: &Features, train: &Features) -> Vec<usize> {
        query
            .descriptors
            .iter()
            .map(|q| {
                (0..train.descriptors.len())
                    .min_by_key(|&j| distance2(q, &train.descriptors[j]))
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn search_effort_decides_how_often_the_true_nearest_neighbour_is_found() {
        // Uniform random descriptors: the hardest case for k-d trees.
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let train = descriptors(1500, &mut rng);
        let query = descriptors(300, &mut rng);
        let truth = exact_nearest(&query, &train);
        let found = |checks: i32| {
            let mut index = Index::new(&train, checks).unwrap();
            // A ratio of 1 keeps every first neighbour the search found.
            let got = index
                .nearest(&query.descriptor_mat().unwrap(), 1.0)
                .unwrap();
            got.iter()
                .zip(&truth)
                .filter(|(g, t)| **g == Some(**t))
                .count()
        };
        let (low, high, unbounded) = (found(1), found(512), found(1_000_000));
        // Unbounded, the search visits every leaf: exact (ties aside).
        assert!(unbounded >= 297, "exact search found {unbounded} of 300");
        assert!(
            low < high && high <= unbounded && low < 150,
            "true nearest neighbours found with 1, 512 and unbounded checks: {low}, {high}, {unbounded}"
        );
    }
}

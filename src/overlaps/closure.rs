//! Closing the overlap graph: photo pairs retrieval never proposed, found through a verified
//! partner they share. On a plane (a deck, a wall, a pier face) the two homographies through
//! the partner predict how much the pair overlaps, so only pairs predicted to overlap are tried;
//! where no such prediction exists, pairs with several partners in common are. A pair predicted
//! to overlap less is still tried when the prediction carries a defect of one photo onto a
//! defect of the same class in the other: that is where defect matches come from.
//! The pairs this proposes do not depend on the order in which matching ran: it is run again
//! after every match until it proposes nothing.

use std::collections::{BTreeMap, HashMap, HashSet};

use trestle_vision::geometry::{apply, clip_convex, inverse, mul, polygon_area, Mat3};

/// A verified pair, `h` mapping a to b where a homography explained it.
#[derive(Debug, Clone)]
pub struct Edge {
    pub a: i64,
    pub b: i64,
    pub h: Option<Mat3>,
    /// Its verified keypoint matches: the placement trusts the strongest pairs first.
    pub inliers: i64,
}

#[derive(Debug, Clone, Copy)]
pub struct Closure {
    /// Predicted overlap (of the smaller footprint) a pair needs through some partner …
    pub min_overlap: f64,
    /// … or, with no homography path, this many verified partners in common …
    pub common: usize,
    /// … or any predicted overlap that brings a defect of one onto a defect of the other.
    pub defects: bool,
}

/// A defect's class and bounding box (x, y, w, h), in its photo's pixels.
pub type Region = (String, [f64; 4]);

/// Slack around a mapped box: predictions through two homographies are a few pixels off.
const DEFECT_MARGIN_PX: f64 = 20.0;

/// Whether `h` (photo a to photo b) carries some region of `a` onto a region of `b` of the
/// same class (bounding boxes, with a margin).
pub fn defects_meet(h: &Mat3, a: &[Region], b: &[Region]) -> bool {
    a.iter().any(|(class, [x, y, w, hh])| {
        let Some(mapped) = [(*x, *y), (x + w, *y), (x + w, y + hh), (*x, y + hh)]
            .iter()
            .map(|&(px, py)| apply(h, px, py))
            .collect::<Option<Vec<_>>>()
        else {
            return false;
        };
        let (x0, x1) = mapped.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
            (lo.min(p.0), hi.max(p.0))
        });
        let (y0, y1) = mapped.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
            (lo.min(p.1), hi.max(p.1))
        });
        b.iter().any(|(other, [bx, by, bw, bh])| {
            other == class
                && x0 <= bx + bw + DEFECT_MARGIN_PX
                && x1 >= bx - DEFECT_MARGIN_PX
                && y0 <= by + bh + DEFECT_MARGIN_PX
                && y1 >= by - DEFECT_MARGIN_PX
        })
    })
}

/// How much of the smaller photo the other covers when `h` maps photo a (`size_a`) into photo
/// b (`size_b`); None when the corners do not map (the plane turns away).
pub fn footprint_overlap(h: &Mat3, size_a: (u32, u32), size_b: (u32, u32)) -> Option<f64> {
    let (wa, ha) = (f64::from(size_a.0), f64::from(size_a.1));
    let (wb, hb) = (f64::from(size_b.0), f64::from(size_b.1));
    let corners = [(0.0, 0.0), (wa, 0.0), (wa, ha), (0.0, ha)];
    let mapped: Vec<(f64, f64)> = corners
        .iter()
        .map(|&(x, y)| apply(h, x, y))
        .collect::<Option<_>>()?;
    let rect = [(0.0, 0.0), (wb, 0.0), (wb, hb), (0.0, hb)];
    let area_a = polygon_area(&mapped).abs();
    if !area_a.is_finite() || area_a < 1.0 {
        return None;
    }
    let shared = polygon_area(&clip_convex(&mapped, &rect)).abs();
    Some(shared / area_a.min(wb * hb))
}

/// Whether a pair predicted by `h` (photo a to photo b) is worth matching under the closure's
/// rule: the predicted overlap reaches `min_overlap`, or a defect of one lands on a same-class
/// defect of the other. None when `h` predicts nothing (the plane turns away).
pub fn worth_matching(
    h: &Mat3,
    size_a: (u32, u32),
    size_b: (u32, u32),
    defects_a: &[Region],
    defects_b: &[Region],
    rule: &Closure,
) -> Option<bool> {
    let predicted = footprint_overlap(h, size_a, size_b)?;
    Some(
        predicted >= rule.min_overlap
            || (rule.defects && predicted > 0.0 && defects_meet(h, defects_a, defects_b)),
    )
}

/// The pairs to match next: not matched yet (`matched`), sharing a verified partner, and
/// predicted to overlap (or with `common` partners in common where nothing predicts, or
/// predicted to bring their `defects` together). Those with the most partners in common
/// come first. A matched pair in `retry` (it failed with nothing predicting it) comes again
/// only where a homography path predicts it worth matching.
pub fn candidates(
    edges: &[Edge],
    matched: &HashSet<(i64, i64)>,
    retry: &HashSet<(i64, i64)>,
    sizes: &HashMap<i64, (u32, u32)>,
    defects: &HashMap<i64, Vec<Region>>,
    rule: Closure,
) -> Vec<(i64, i64)> {
    let none = Vec::new();
    // Each photo's verified partners, with the homography from the photo to the partner.
    let mut partners: BTreeMap<i64, Vec<(i64, Option<Mat3>)>> = BTreeMap::new();
    for e in edges {
        partners.entry(e.a).or_default().push((e.b, e.h));
        partners
            .entry(e.b)
            .or_default()
            .push((e.a, e.h.as_ref().and_then(inverse)));
    }
    // (x, z) -> (paths through a partner, whether some path predicts, whether one predicts
    // the pair worth matching)
    let mut found: BTreeMap<(i64, i64), (usize, bool, bool)> = BTreeMap::new();
    for (&_y, list) in &partners {
        for (i, &(x, hyx)) in list.iter().enumerate() {
            for &(z, hyz) in &list[i + 1..] {
                let (lo, hi) = (x.min(z), x.max(z));
                if lo == hi || (matched.contains(&(lo, hi)) && !retry.contains(&(lo, hi))) {
                    continue;
                }
                // x -> y -> z: the inverse of (y -> x), then (y -> z).
                let hxz = match (hyx.as_ref().and_then(inverse), hyz) {
                    (Some(hxy), Some(hyz)) => Some(mul(&hyz, &hxy)),
                    _ => None,
                };
                let entry = found.entry((lo, hi)).or_insert((0, false, false));
                entry.0 += 1;
                if entry.2 {
                    continue;
                }
                let worth = match (&hxz, sizes.get(&x), sizes.get(&z)) {
                    (Some(h), Some(&sx), Some(&sz)) => worth_matching(
                        h,
                        sx,
                        sz,
                        defects.get(&x).unwrap_or(&none),
                        defects.get(&z).unwrap_or(&none),
                        &rule,
                    ),
                    _ => None,
                };
                if let Some(worth) = worth {
                    entry.1 = true;
                    entry.2 = worth;
                }
            }
        }
    }
    let mut chosen: Vec<((i64, i64), usize)> = found
        .into_iter()
        .filter(|(pair, (paths, predicted, worth))| {
            if *predicted {
                *worth
            } else {
                *paths >= rule.common && !retry.contains(pair)
            }
        })
        .map(|(pair, (paths, _, _))| (pair, paths))
        .collect();
    // Likeliest first: the pairs with the most verified partners in common.
    chosen.sort_by_key(|&(pair, paths)| (std::cmp::Reverse(paths), pair));
    chosen.into_iter().map(|(pair, _)| pair).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shift(dx: f64, dy: f64) -> Mat3 {
        [[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]]
    }

    #[test]
    fn overlap_of_shifted_footprints() {
        let s = (100, 100);
        assert!((footprint_overlap(&shift(-50.0, 0.0), s, s).unwrap() - 0.5).abs() < 1e-9);
        assert!((footprint_overlap(&shift(-30.0, -30.0), s, s).unwrap() - 0.49).abs() < 1e-9);
        assert_eq!(footprint_overlap(&shift(-150.0, 0.0), s, s), Some(0.0));
    }

    #[test]
    fn proposes_pairs_the_homographies_say_overlap() {
        // Photos 1..=4 along a line, each 40 px right of the last (100 px wide): 1~2, 2~3, 3~4
        // verified. Through 2, 1 and 3 overlap by 20 %; through 3, 2 and 4 too; 1 and 4 share
        // no partner. A homography maps a point of `a` into `b`: x_b = x_a - 40.
        let edges: Vec<Edge> = [(1, 2), (2, 3), (3, 4)]
            .iter()
            .map(|&(a, b)| Edge {
                a,
                b,
                h: Some(shift(-40.0, 0.0)),
                inliers: 50,
            })
            .collect();
        let sizes: HashMap<i64, (u32, u32)> = (1..=4).map(|i| (i, (100, 100))).collect();
        let rule = Closure {
            min_overlap: 0.1,
            common: 2,
            defects: true,
        };
        let none = HashSet::new();
        let no_defects = HashMap::new();
        assert_eq!(
            candidates(&edges, &none, &none, &sizes, &no_defects, rule),
            vec![(1, 3), (2, 4)]
        );
        // Asking for more overlap than 20 % proposes nothing; matched pairs are not proposed.
        let strict = Closure {
            min_overlap: 0.3,
            ..rule
        };
        assert!(candidates(&edges, &none, &none, &sizes, &no_defects, strict).is_empty());
        // … unless the prediction brings a crack of 2 onto a crack of 4: 2's crack at x 85..95
        // lands at 5..15 in 4 (80 px left); a crack of 1 at the same place lands off 3's crack.
        let crack = |x: f64| ("crack".to_string(), [x, 40.0, 10.0, 20.0]);
        let defects: HashMap<i64, Vec<Region>> = [
            (1, vec![crack(85.0)]),
            (2, vec![crack(85.0)]),
            (3, vec![crack(70.0)]),
            (4, vec![crack(8.0)]),
        ]
        .into();
        assert_eq!(
            candidates(&edges, &none, &none, &sizes, &defects, strict),
            vec![(2, 4)]
        );
        let blind = Closure {
            defects: false,
            ..strict
        };
        assert!(candidates(&edges, &none, &none, &sizes, &defects, blind).is_empty());
        let done: HashSet<(i64, i64)> = [(1, 3)].into();
        assert_eq!(
            candidates(&edges, &done, &none, &sizes, &no_defects, rule),
            vec![(2, 4)]
        );
        // A matched pair that failed with nothing predicting it comes again once predicted …
        assert_eq!(
            candidates(&edges, &done, &done, &sizes, &no_defects, rule),
            vec![(1, 3), (2, 4)]
        );
        // … and not where the prediction says it is not worth it.
        assert!(candidates(&edges, &done, &done, &sizes, &no_defects, strict).is_empty());
        // Without homographies, one partner in common is not enough; two are.
        let bare: Vec<Edge> = [(1, 2), (2, 3), (1, 4), (4, 3)]
            .iter()
            .map(|&(a, b)| Edge {
                a,
                b,
                h: None,
                inliers: 50,
            })
            .collect();
        assert_eq!(
            candidates(&bare, &none, &none, &sizes, &no_defects, rule),
            vec![(1, 3), (2, 4)]
        );
        let one = Closure { common: 3, ..rule };
        assert!(candidates(&bare, &none, &none, &sizes, &no_defects, one).is_empty());
        // Partners in common predict nothing: a failed pair is not tried again on them.
        let failed: HashSet<(i64, i64)> = [(1, 3)].into();
        assert_eq!(
            candidates(&bare, &failed, &failed, &sizes, &no_defects, rule),
            vec![(2, 4)]
        );
    }

    #[test]
    fn worth_matching_follows_the_closure_rule() {
        let rule = Closure {
            min_overlap: 0.15,
            common: 3,
            defects: true,
        };
        let s = (100, 100);
        // 50 % overlap: worth it; 10 %: not, unless a crack lands on a crack; none: never.
        assert_eq!(
            worth_matching(&shift(-50.0, 0.0), s, s, &[], &[], &rule),
            Some(true)
        );
        assert_eq!(
            worth_matching(&shift(-90.0, 0.0), s, s, &[], &[], &rule),
            Some(false)
        );
        let crack = |x: f64| ("crack".to_string(), [x, 40.0, 5.0, 20.0]);
        let h = shift(-90.0, 0.0);
        assert_eq!(
            worth_matching(&h, s, s, &[crack(93.0)], &[crack(4.0)], &rule),
            Some(true)
        );
        let blind = Closure {
            defects: false,
            ..rule
        };
        assert_eq!(
            worth_matching(&h, s, s, &[crack(93.0)], &[crack(4.0)], &blind),
            Some(false)
        );
        assert_eq!(
            worth_matching(
                &shift(-300.0, 0.0),
                s,
                s,
                &[crack(93.0)],
                &[crack(4.0)],
                &rule
            ),
            Some(false)
        );
    }

    #[test]
    fn the_likeliest_pairs_come_first() {
        // No homographies: 10 and 11 share four partners (1-4), 1 and 2 three (10-12), the
        // other pairs two.
        let edges: Vec<Edge> = [(1, 10), (1, 11), (1, 12), (2, 10), (2, 11), (2, 12)]
            .into_iter()
            .chain([(3, 10), (3, 11), (4, 10), (4, 11)])
            .map(|(a, b)| Edge {
                a,
                b,
                h: None,
                inliers: 50,
            })
            .collect();
        let rule = Closure {
            min_overlap: 0.1,
            common: 2,
            defects: false,
        };
        let found = candidates(
            &edges,
            &HashSet::new(),
            &HashSet::new(),
            &HashMap::new(),
            &HashMap::new(),
            rule,
        );
        assert_eq!(found[..2], [(10, 11), (1, 2)], "{found:?}");
        assert!(found.contains(&(3, 4)) && found.len() == 9, "{found:?}");
    }
}

//! Where the verified photos put each other. On a plane (a deck, a wall, a pier face) every
//! verified homography ties two photos together; chaining them places each connected group of
//! photos in one common frame, so the homography between any two photos of a group follows,
//! and with it how much they overlap — before they are matched. Matching uses it to skip
//! retrieval's candidates that the verified photos already place apart: on a texture where
//! retrieval scores barely separate overlapping photos from the rest, those are most of its
//! candidates. No 3D model: a photo's place is a homography to its group's frame.

use std::collections::{HashMap, VecDeque};

use super::closure::Edge;
use trestle_core::chains::Joined;
use trestle_vision::geometry::{inverse, mul, Mat3};

const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Each placed photo's group and its homography from the photo into the group's frame, and
/// the verified homographies it was placed by.
#[derive(Debug, Default, Clone)]
pub struct Placement {
    at: HashMap<i64, (usize, Mat3)>,
    /// (a, b, homography a -> b, inliers)
    edges: Vec<(i64, i64, Mat3, i64)>,
}

impl Placement {
    /// Places the photos of `edges` (those with a homography) along the strongest pairs: a
    /// spanning forest of the verified pairs, most inliers first (Kruskal), each group placed
    /// breadth first along it from its lowest photo id. A weak pair (a repetitive texture's
    /// 15 to 25 inliers) then places nothing that stronger pairs place already: chained in
    /// photo-id order instead, such pairs put a third of the true pairs of a simulated
    /// hand-held survey in the wrong place.
    pub fn new(edges: &[Edge]) -> Self {
        let mut p = Self {
            edges: edges
                .iter()
                .filter_map(|e| Some((e.a, e.b, e.h?, e.inliers)))
                .filter(|(_, _, h, _)| inverse(h).is_some())
                .collect(),
            ..Self::default()
        };
        p.place();
        p
    }

    /// Records a new verified homography `h` from photo `a` to photo `b` with its `inliers`,
    /// and places the photos again.
    pub fn add(&mut self, a: i64, b: i64, h: &Mat3, inliers: i64) {
        if inverse(h).is_some() {
            self.edges.push((a, b, *h, inliers));
            self.place();
        }
    }

    fn place(&mut self) {
        let mut photos: Vec<i64> = self.edges.iter().flat_map(|e| [e.0, e.1]).collect();
        photos.sort_unstable();
        photos.dedup();
        let index: HashMap<i64, usize> = photos.iter().enumerate().map(|(i, &p)| (p, i)).collect();
        let mut order: Vec<&(i64, i64, Mat3, i64)> = self.edges.iter().collect();
        order.sort_by_key(|e| (std::cmp::Reverse(e.3), e.0.min(e.1), e.0.max(e.1)));
        let mut joined = Joined::new(photos.len());
        let mut next: HashMap<i64, Vec<(i64, Mat3)>> = HashMap::new();
        for &&(a, b, h, _) in &order {
            if !joined.join(index[&a], index[&b]) {
                continue;
            }
            let Some(back) = inverse(&h) else { continue };
            next.entry(a).or_default().push((b, h));
            next.entry(b).or_default().push((a, back));
        }
        self.at.clear();
        let mut groups = 0;
        for root in photos {
            if self.at.contains_key(&root) {
                continue;
            }
            let group = groups;
            groups += 1;
            self.at.insert(root, (group, IDENTITY));
            let mut queue = VecDeque::from([root]);
            while let Some(x) = queue.pop_front() {
                let tx = self.at[&x].1;
                let mut around = next.get(&x).cloned().unwrap_or_default();
                around.sort_by_key(|(y, _)| *y);
                for (y, hxy) in around {
                    if self.at.contains_key(&y) {
                        continue;
                    }
                    // y -> frame: y -> x (the inverse of x -> y), then x -> frame.
                    if let Some(hyx) = inverse(&hxy) {
                        self.at.insert(y, (group, mul(&tx, &hyx)));
                        queue.push_back(y);
                    }
                }
            }
        }
    }

    /// The homography from photo `a` to photo `b`, where both are placed in one group.
    pub fn between(&self, a: i64, b: i64) -> Option<Mat3> {
        let (ga, ta) = self.at.get(&a)?;
        let (gb, tb) = self.at.get(&b)?;
        (ga == gb).then(|| inverse(tb).map(|tb_inv| mul(&tb_inv, ta)))?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trestle_vision::geometry::apply;

    fn shift(dx: f64, dy: f64) -> Mat3 {
        [[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]]
    }

    fn scale_shift(s: f64, dx: f64, dy: f64) -> Mat3 {
        [[s, 0.0, dx], [0.0, s, dy], [0.0, 0.0, 1.0]]
    }

    fn close(a: &Mat3, b: &Mat3) -> bool {
        [(0.0, 0.0), (100.0, 0.0), (37.0, 80.0)]
            .iter()
            .all(|&(x, y)| {
                let (p, q) = (apply(a, x, y).unwrap(), apply(b, x, y).unwrap());
                (p.0 - q.0).abs() < 1e-6 && (p.1 - q.1).abs() < 1e-6
            })
    }

    #[test]
    fn chains_homographies_through_the_graph() {
        // A strip of photos: x_b = x_a - 40 from each photo to the next, and 4 -> 5 also zooms.
        let mut edges: Vec<Edge> = [(1, 2), (2, 3), (3, 4)]
            .iter()
            .map(|&(a, b)| Edge {
                a,
                b,
                h: Some(shift(-40.0, 0.0)),
                inliers: 50,
            })
            .collect();
        edges.push(Edge {
            a: 4,
            b: 5,
            h: Some(scale_shift(2.0, -10.0, 5.0)),
            inliers: 50,
        });
        // A pair without a homography places nothing; 7 ~ 8 is a second group.
        edges.push(Edge {
            a: 5,
            b: 6,
            h: None,
            inliers: 50,
        });
        edges.push(Edge {
            a: 7,
            b: 8,
            h: Some(shift(0.0, -30.0)),
            inliers: 50,
        });
        let p = Placement::new(&edges);
        assert!(close(&p.between(1, 4).unwrap(), &shift(-120.0, 0.0)));
        assert!(close(&p.between(4, 1).unwrap(), &shift(120.0, 0.0)));
        // 2 -> 4 -> 5: shifted 80 px left, then zoomed.
        let expected = mul(&scale_shift(2.0, -10.0, 5.0), &shift(-80.0, 0.0));
        assert!(close(&p.between(2, 5).unwrap(), &expected));
        assert!(p.between(1, 6).is_none(), "6 has no homography");
        assert!(p.between(1, 7).is_none(), "different groups");
        assert!(close(&p.between(7, 8).unwrap(), &shift(0.0, -30.0)));
    }

    #[test]
    fn the_strongest_pairs_place_the_photos() {
        // 1 -> 2 -> 3 verified with many inliers; 1 ~ 3 also verified, weakly and wrongly (a
        // repetitive texture): 3 is placed through 2, not by the weak pair.
        let edge = |a, b, h, inliers| Edge {
            a,
            b,
            h: Some(h),
            inliers,
        };
        let edges = [
            edge(1, 3, shift(300.0, 0.0), 18),
            edge(1, 2, shift(-40.0, 0.0), 400),
            edge(2, 3, shift(-40.0, 0.0), 350),
        ];
        let p = Placement::new(&edges);
        assert!(close(&p.between(1, 3).unwrap(), &shift(-80.0, 0.0)));
        // A stronger pair added later takes the weak one's place.
        let mut p = Placement::new(&[edge(4, 5, shift(0.0, 90.0), 16)]);
        p.add(4, 6, &shift(0.0, -20.0), 200);
        p.add(6, 5, &shift(0.0, -20.0), 180);
        assert!(close(&p.between(4, 5).unwrap(), &shift(0.0, -40.0)));
    }

    #[test]
    fn new_pairs_place_photos_and_join_groups() {
        let mut p = Placement::new(&[
            Edge {
                a: 1,
                b: 2,
                h: Some(shift(-40.0, 0.0)),
                inliers: 50,
            },
            Edge {
                a: 3,
                b: 4,
                h: Some(shift(0.0, -50.0)),
                inliers: 50,
            },
        ]);
        // 9 is new: verified against 2, it lands 40 px right of 2 (x_2 = x_9 + 40).
        p.add(9, 2, &shift(40.0, 0.0), 50);
        assert!(close(&p.between(1, 9).unwrap(), &shift(-80.0, 0.0)));
        assert!(p.between(9, 3).is_none());
        // 9 ~ 3 joins the two groups: 1 -> 4 is 1 -> 9 -> 3 -> 4.
        p.add(9, 3, &shift(-10.0, 0.0), 50);
        let expected = mul(&shift(0.0, -50.0), &shift(-90.0, 0.0));
        assert!(close(&p.between(1, 4).unwrap(), &expected));
        assert!(close(
            &p.between(4, 2).unwrap(),
            &inverse(&shift(-50.0, -50.0)).unwrap()
        ));
        // Two unplaced photos make a group of their own.
        p.add(20, 21, &shift(5.0, 5.0), 50);
        assert!(close(&p.between(21, 20).unwrap(), &shift(-5.0, -5.0)));
    }
}

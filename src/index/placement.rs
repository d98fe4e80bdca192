//! Where the verified photos put each other. On a plane (a deck, a wall, a pier face) every
//! verified homography ties two photos together; chaining them places each connected group of
//! photos in one common frame, so the homography between any two photos of a group follows,
//! and with it how much they overlap — before they are matched. Matching uses it to skip
//! retrieval's candidates that the verified photos already place apart: on a texture where
//! retrieval scores barely separate overlapping photos from the rest, those are most of its
//! candidates. No 3D model: a photo's place is a homography to its group's frame.

use std::collections::{HashMap, VecDeque};

use super::closure::Edge;
use crate::vision::geometry::{inverse, mul, Mat3};

const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Each placed photo's group and its homography from the photo into the group's frame.
#[derive(Debug, Default, Clone)]
pub struct Placement {
    at: HashMap<i64, (usize, Mat3)>,
    groups: usize,
}

impl Placement {
    /// Places the photos of `edges` (those with a homography), breadth first from the lowest
    /// photo id of each group, so each photo is reached through as few homographies as possible.
    pub fn new(edges: &[Edge]) -> Self {
        let mut next: HashMap<i64, Vec<(i64, Mat3)>> = HashMap::new();
        for e in edges {
            let Some(h) = e.h else { continue };
            let Some(back) = inverse(&h) else { continue };
            next.entry(e.a).or_default().push((e.b, h));
            next.entry(e.b).or_default().push((e.a, back));
        }
        let mut roots: Vec<i64> = next.keys().copied().collect();
        roots.sort_unstable();
        let mut p = Self::default();
        for root in roots {
            if p.at.contains_key(&root) {
                continue;
            }
            let group = p.groups;
            p.groups += 1;
            p.at.insert(root, (group, IDENTITY));
            let mut queue = VecDeque::from([root]);
            while let Some(x) = queue.pop_front() {
                let tx = p.at[&x].1;
                let mut around = next[&x].clone();
                around.sort_by_key(|(y, _)| *y);
                for (y, hxy) in around {
                    if p.at.contains_key(&y) {
                        continue;
                    }
                    // y -> frame: y -> x (the inverse of x -> y), then x -> frame.
                    if let Some(hyx) = inverse(&hxy) {
                        p.at.insert(y, (group, mul(&tx, &hyx)));
                        queue.push_back(y);
                    }
                }
            }
        }
        p
    }

    /// Records a new verified homography `h` from photo `a` to photo `b`: an unplaced photo
    /// joins the other's group; two groups become one (the second moved into the first's frame).
    pub fn add(&mut self, a: i64, b: i64, h: &Mat3) {
        let Some(back) = inverse(h) else { return };
        match (self.at.get(&a).copied(), self.at.get(&b).copied()) {
            (None, None) => {
                let group = self.groups;
                self.groups += 1;
                self.at.insert(a, (group, IDENTITY));
                self.at.insert(b, (group, back));
            }
            (Some((g, ta)), None) => {
                self.at.insert(b, (g, mul(&ta, &back)));
            }
            (None, Some((g, tb))) => {
                self.at.insert(a, (g, mul(&tb, h)));
            }
            (Some((ga, ta)), Some((gb, tb))) if ga != gb => {
                // b's place in a's frame is ta·h⁻¹; everything of b's group moves with b.
                let Some(tb_inv) = inverse(&tb) else { return };
                let moved = mul(&mul(&ta, &back), &tb_inv);
                for (group, t) in self.at.values_mut() {
                    if *group == gb {
                        *group = ga;
                        *t = mul(&moved, t);
                    }
                }
            }
            _ => {}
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
    use crate::vision::geometry::apply;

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
            })
            .collect();
        edges.push(Edge {
            a: 4,
            b: 5,
            h: Some(scale_shift(2.0, -10.0, 5.0)),
        });
        // A pair without a homography places nothing; 7 ~ 8 is a second group.
        edges.push(Edge {
            a: 5,
            b: 6,
            h: None,
        });
        edges.push(Edge {
            a: 7,
            b: 8,
            h: Some(shift(0.0, -30.0)),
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
    fn new_pairs_place_photos_and_join_groups() {
        let mut p = Placement::new(&[
            Edge {
                a: 1,
                b: 2,
                h: Some(shift(-40.0, 0.0)),
            },
            Edge {
                a: 3,
                b: 4,
                h: Some(shift(0.0, -50.0)),
            },
        ]);
        // 9 is new: verified against 2, it lands 40 px right of 2 (x_2 = x_9 + 40).
        p.add(9, 2, &shift(40.0, 0.0));
        assert!(close(&p.between(1, 9).unwrap(), &shift(-80.0, 0.0)));
        assert!(p.between(9, 3).is_none());
        // 9 ~ 3 joins the two groups: 1 -> 4 is 1 -> 9 -> 3 -> 4.
        p.add(9, 3, &shift(-10.0, 0.0));
        let expected = mul(&shift(0.0, -50.0), &shift(-90.0, 0.0));
        assert!(close(&p.between(1, 4).unwrap(), &expected));
        assert!(close(
            &p.between(4, 2).unwrap(),
            &inverse(&shift(-50.0, -50.0)).unwrap()
        ));
        // Two unplaced photos make a group of their own.
        p.add(20, 21, &shift(5.0, 5.0));
        assert!(close(&p.between(21, 20).unwrap(), &shift(-5.0, -5.0)));
    }
}

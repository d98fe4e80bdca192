//! One crack, one detection. The model sees a long crack in pieces: it fades where the crack
//! narrows, and one threshold cuts it there. Two steps put the pieces back together, per class
//! and each only where the manifest asks for it:
//! - **hysteresis**: a region is seeded where the probability reaches the class's threshold,
//!   and grows through the pixels at or above its lower `continue` threshold, so a crack is
//!   followed through its faint stretches without letting faint texture start a detection;
//! - **joining**: fragments whose skeleton ends lie within the class's `join_gap` of each other
//!   and point at each other (each end's direction within [`MAX_TURN_DEG`] of the line to the
//!   other end, widened by the angle that [`TOUCHING_PX`] subtends there) are one crack. Ends
//!   closer than [`TOUCHING_PX`] join whatever their direction;
//! - **branches**: a fragment's end that points at another fragment's skeleton within the
//!   class's `branch_gap` joins it (a branch running into its crack, a T), though the other
//!   fragment has no end there.

use trestle_core::chains::Joined;

/// The largest angle between an end's direction and the line to the other end, degrees.
pub const MAX_TURN_DEG: f64 = 35.0;
/// Ends this close join whatever their direction (pixels).
pub const TOUCHING_PX: f64 = 4.0;
/// How far back along the skeleton an end's direction is measured (pixels).
const DIRECTION_STEPS: usize = 12;

/// Pixels at or above `low` that are 8-connected to a pixel at or above `high`, as 0/1.
pub fn hysteresis(map: &[f32], width: u32, height: u32, high: f32, low: f32) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0u8; w * h];
    let mut stack: Vec<usize> = Vec::new();
    for (i, &p) in map.iter().enumerate() {
        if p >= high && out[i] == 0 {
            out[i] = 1;
            stack.push(i);
            while let Some(at) = stack.pop() {
                let (x, y) = (at % w, at / w);
                for ny in y.saturating_sub(1)..(y + 2).min(h) {
                    for nx in x.saturating_sub(1)..(x + 2).min(w) {
                        let n = ny * w + nx;
                        if out[n] == 0 && map[n] >= low {
                            out[n] = 1;
                            stack.push(n);
                        }
                    }
                }
            }
        }
    }
    out
}

/// One end of a fragment's skeleton, in photo pixels, with the unit direction in which the
/// skeleton leaves through it (None for a fragment too short to have one).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct End {
    pub x: f64,
    pub y: f64,
    pub direction: Option<(f64, f64)>,
}

/// The ends of a skeleton (0/1, `w`×`h`, its top-left pixel at `origin` in the photo).
pub fn ends(skeleton: &[u8], w: usize, h: usize, origin: (f64, f64)) -> Vec<End> {
    let on = |x: i64, y: i64| {
        x >= 0
            && y >= 0
            && (x as usize) < w
            && (y as usize) < h
            && skeleton[y as usize * w + x as usize] != 0
    };
    let neighbours = |x: i64, y: i64| {
        let mut n = Vec::with_capacity(8);
        for dy in -1..=1 {
            for dx in -1..=1 {
                if (dx, dy) != (0, 0) && on(x + dx, y + dy) {
                    n.push((x + dx, y + dy));
                }
            }
        }
        n
    };
    let place = |x: i64, y: i64| (origin.0 + x as f64, origin.1 + y as f64);
    let mut out = Vec::new();
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            if !on(x, y) {
                continue;
            }
            let first = neighbours(x, y);
            if first.len() > 1 {
                continue;
            }
            let (px, py) = place(x, y);
            // Walk back along the skeleton, breadth first, to the pixel DIRECTION_STEPS away.
            let mut seen = vec![(x, y)];
            let mut front = vec![(x, y)];
            for _ in 0..DIRECTION_STEPS {
                let mut next = Vec::new();
                for &(fx, fy) in &front {
                    for q in neighbours(fx, fy) {
                        if !seen.contains(&q) {
                            seen.push(q);
                            next.push(q);
                        }
                    }
                }
                if next.is_empty() {
                    break;
                }
                front = next;
            }
            let n = front.len() as f64;
            let (bx, by) = front.iter().fold((0.0, 0.0), |(sx, sy), &(fx, fy)| {
                (sx + fx as f64 / n, sy + fy as f64 / n)
            });
            let (dx, dy) = (x as f64 - bx, y as f64 - by);
            let len = dx.hypot(dy);
            out.push(End {
                x: px,
                y: py,
                direction: (len >= 2.0).then(|| (dx / len, dy / len)),
            });
        }
    }
    out
}

/// Whether end `e` points at the point `(x, y)`, `d` pixels away: its direction within
/// [`MAX_TURN_DEG`] of the line to it, plus the angle under which a disc of [`TOUCHING_PX`]
/// around the point is seen (so that near points are not judged on a pixel's rounding).
fn points_at(e: &End, (x, y): (f64, f64), d: f64) -> bool {
    let Some((dx, dy)) = e.direction else {
        return false;
    };
    let allowed = MAX_TURN_DEG.to_radians() + (TOUCHING_PX / d).min(1.0).asin();
    let cos = (dx * (x - e.x) + dy * (y - e.y)) / d;
    cos >= allowed.min(std::f64::consts::FRAC_PI_2).cos()
}

/// Whether two ends of different fragments continue each other across at most `gap` pixels.
pub fn continues(a: &End, b: &End, gap: f64) -> bool {
    let d = (b.x - a.x).hypot(b.y - a.y);
    if d <= TOUCHING_PX {
        return true;
    }
    d <= gap && points_at(a, (b.x, b.y), d) && points_at(b, (a.x, a.y), d)
}

/// Whether end `e` runs into a fragment whose skeleton pixels are `skeleton`: some pixel
/// within `gap` that the end points at.
pub fn runs_into(e: &End, skeleton: &[(f64, f64)], gap: f64) -> bool {
    skeleton.iter().any(|&(x, y)| {
        let d = (x - e.x).hypot(y - e.y);
        d <= TOUCHING_PX || (d <= gap && points_at(e, (x, y), d))
    })
}

/// One fragment as joining sees it: its skeleton's ends, its skeleton pixels and their
/// bounding box `[x0, y0, x1, y1]` (photo pixels).
#[derive(Debug, Clone, Default)]
pub struct Fragment {
    pub ends: Vec<End>,
    pub skeleton: Vec<(f64, f64)>,
    pub bounds: [f64; 4],
}

impl Fragment {
    pub fn new(ends: Vec<End>, skeleton: Vec<(f64, f64)>) -> Fragment {
        let mut bounds = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
        let points = skeleton
            .iter()
            .copied()
            .chain(ends.iter().map(|e| (e.x, e.y)));
        for (x, y) in points {
            bounds = [
                bounds[0].min(x),
                bounds[1].min(y),
                bounds[2].max(x),
                bounds[3].max(y),
            ];
        }
        Fragment {
            ends,
            skeleton,
            bounds,
        }
    }

    /// Whether the point lies within `gap` of the bounding box.
    fn near(&self, (x, y): (f64, f64), gap: f64) -> bool {
        let [x0, y0, x1, y1] = self.bounds;
        x >= x0 - gap && x <= x1 + gap && y >= y0 - gap && y <= y1 + gap
    }
}

/// Groups fragments that continue each other (end to end within `gap`) or run into each other
/// (an end into a skeleton within `branch_gap`, where given), directly or through others: the
/// group index of every fragment, groups numbered from 0 in order of first member.
pub fn groups(fragments: &[Fragment], gap: f64, branch_gap: Option<f64>) -> Vec<usize> {
    let mut joined = Joined::new(fragments.len());
    let all: Vec<(usize, &End)> = fragments
        .iter()
        .enumerate()
        .flat_map(|(i, f)| f.ends.iter().map(move |e| (i, e)))
        .collect();
    for (k, &(i, a)) in all.iter().enumerate() {
        for &(j, b) in &all[k + 1..] {
            if i != j && continues(a, b, gap) {
                joined.join(i, j);
            }
        }
    }
    if let Some(branch_gap) = branch_gap {
        for &(i, e) in &all {
            for (j, f) in fragments.iter().enumerate() {
                if i != j
                    && f.near((e.x, e.y), branch_gap)
                    && joined.root(i) != joined.root(j)
                    && runs_into(e, &f.skeleton, branch_gap)
                {
                    joined.join(i, j);
                }
            }
        }
    }
    let mut number = vec![usize::MAX; fragments.len()];
    let mut next = 0;
    (0..fragments.len())
        .map(|i| {
            let r = joined.root(i);
            if number[r] == usize::MAX {
                number[r] = next;
                next += 1;
            }
            number[r]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn end(x: f64, y: f64, d: Option<(f64, f64)>) -> End {
        End { x, y, direction: d }
    }

    #[test]
    fn hysteresis_grows_from_seeds_through_faint_pixels_only() {
        // One row: a seed (0.9), a faint stretch (0.4) and, past a gap (0.1), faint texture.
        let map = [0.4, 0.9, 0.4, 0.4, 0.1, 0.4, 0.4];
        assert_eq!(
            hysteresis(&map, 7, 1, 0.65, 0.35),
            vec![1, 1, 1, 1, 0, 0, 0]
        );
        // Without a seed nothing starts.
        assert_eq!(hysteresis(&[0.5; 4], 2, 2, 0.65, 0.35), vec![0; 4]);
        // Diagonal neighbours count.
        let map = [0.9, 0.0, 0.0, 0.5];
        assert_eq!(hysteresis(&map, 2, 2, 0.65, 0.35), vec![1, 0, 0, 1]);
    }

    #[test]
    fn a_line_has_two_ends_pointing_outwards() {
        // A horizontal line of 30 pixels in a 32×3 crop placed at (100, 50).
        let (w, h) = (32, 3);
        let mut skeleton = vec![0u8; w * h];
        for x in 1..31 {
            skeleton[w + x] = 1;
        }
        let mut e = ends(&skeleton, w, h, (100.0, 50.0));
        e.sort_by(|a, b| a.x.total_cmp(&b.x));
        assert_eq!(e.len(), 2);
        assert_eq!((e[0].x, e[0].y), (101.0, 51.0));
        assert_eq!((e[1].x, e[1].y), (130.0, 51.0));
        let (dx, dy) = e[0].direction.unwrap();
        assert!((dx + 1.0).abs() < 1e-9 && dy.abs() < 1e-9, "{dx} {dy}");
        let (dx, _) = e[1].direction.unwrap();
        assert!((dx - 1.0).abs() < 1e-9);
    }

    #[test]
    fn ends_join_when_close_and_pointing_at_each_other() {
        let right = Some((1.0, 0.0));
        let left = Some((-1.0, 0.0));
        // Collinear across a 20 px gap.
        assert!(continues(
            &end(0.0, 0.0, right),
            &end(20.0, 2.0, left),
            30.0
        ));
        // Too far.
        assert!(!continues(
            &end(0.0, 0.0, right),
            &end(40.0, 0.0, left),
            30.0
        ));
        // Side by side, parallel: they point the same way, not at each other.
        assert!(!continues(
            &end(0.0, 0.0, right),
            &end(0.0, 15.0, right),
            30.0
        ));
        // At right angles.
        assert!(!continues(
            &end(0.0, 0.0, right),
            &end(15.0, 0.0, Some((0.0, 1.0))),
            30.0
        ));
        // Touching ends join whatever their direction; a blob without one joins only so.
        assert!(continues(&end(0.0, 0.0, None), &end(3.0, 0.0, right), 30.0));
        assert!(!continues(
            &end(0.0, 0.0, None),
            &end(10.0, 0.0, left),
            30.0
        ));
    }

    #[test]
    fn groups_chain_through_fragments() {
        let r = Some((1.0, 0.0));
        let l = Some((-1.0, 0.0));
        let piece = |x0: f64, x1: f64| {
            let skeleton = (x0 as i64..=x1 as i64).map(|x| (x as f64, 0.0)).collect();
            Fragment::new(vec![end(x0, 0.0, l), end(x1, 0.0, r)], skeleton)
        };
        // Three collinear pieces with 15 px gaps, and one far away.
        let fragments = vec![
            piece(0.0, 50.0),
            piece(200.0, 260.0),
            piece(65.0, 120.0),
            piece(135.0, 185.0),
        ];
        assert_eq!(groups(&fragments, 20.0, None), vec![0, 0, 0, 0]);
        assert_eq!(groups(&fragments, 10.0, None), vec![0, 1, 2, 3]);
        assert!(groups(&[], 20.0, None).is_empty());
    }

    #[test]
    fn a_branch_joins_the_crack_it_runs_into() {
        // A crack along y = 0 from x = 0 to 200, and a branch from (100, 60) up to (100, 25),
        // its upper end pointing at the crack 25 px away, where the crack has no end.
        let crack = Fragment::new(
            vec![
                end(0.0, 0.0, Some((-1.0, 0.0))),
                end(200.0, 0.0, Some((1.0, 0.0))),
            ],
            (0..=200).map(|x| (f64::from(x), 0.0)).collect(),
        );
        let branch = |top: f64, up: (f64, f64)| {
            Fragment::new(
                vec![
                    end(100.0, top, Some(up)),
                    end(100.0, 60.0, Some((0.0, 1.0))),
                ],
                (top as i64..=60).map(|y| (100.0, y as f64)).collect(),
            )
        };
        let pointing = [crack.clone(), branch(25.0, (0.0, -1.0))];
        // End to end they never join: the crack's ends are far off.
        assert_eq!(groups(&pointing, 120.0, None), vec![0, 1]);
        assert_eq!(groups(&pointing, 120.0, Some(30.0)), vec![0, 0]);
        assert_eq!(
            groups(&pointing, 120.0, Some(20.0)),
            vec![0, 1],
            "beyond the branch gap"
        );
        // A piece beside the crack pointing along it, not at it, stays apart.
        let beside = [crack, branch(25.0, (1.0, 0.0))];
        assert_eq!(groups(&beside, 120.0, Some(30.0)), vec![0, 1]);
    }

    #[test]
    fn near_ends_are_judged_with_a_pixel_of_slack() {
        // 8 px apart and 3 px off the line: the line to the other end turns 22° from
        // horizontal, and each end points straight on. Within the cone plus slack.
        let a = end(0.0, 0.0, Some((1.0, 0.0)));
        let b = end(8.0, 3.0, Some((-1.0, 0.0)));
        assert!(continues(&a, &b, 120.0));
        // 104 px apart and 40° off the line: beyond 35° and the 2° of slack there.
        let c = end(80.0, 67.0, Some((-1.0, 0.0)));
        assert!(!continues(&a, &c, 120.0));
    }
}

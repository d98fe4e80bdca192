//! Small plane geometry: 3×3 matrices, homographies, convex polygon overlap.

pub type Mat3 = [[f64; 3]; 3];

pub const IDENTITY: Mat3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

pub fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

pub fn det(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

pub fn inverse(m: &Mat3) -> Option<Mat3> {
    let d = det(m);
    if d.abs() < 1e-12 || !d.is_finite() {
        return None;
    }
    let c =
        |r0: usize, c0: usize, r1: usize, c1: usize| m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0];
    Some([
        [c(1, 1, 2, 2) / d, -c(0, 1, 2, 2) / d, c(0, 1, 1, 2) / d],
        [-c(1, 0, 2, 2) / d, c(0, 0, 2, 2) / d, -c(0, 0, 1, 2) / d],
        [c(1, 0, 2, 1) / d, -c(0, 0, 2, 1) / d, c(0, 0, 1, 1) / d],
    ])
}

/// Applies a homography to a point; None when it maps to infinity (or behind the camera).
pub fn apply(h: &Mat3, x: f64, y: f64) -> Option<(f64, f64)> {
    let w = h[2][0] * x + h[2][1] * y + h[2][2];
    if w <= 1e-9 {
        return None;
    }
    Some((
        (h[0][0] * x + h[0][1] * y + h[0][2]) / w,
        (h[1][0] * x + h[1][1] * y + h[1][2]) / w,
    ))
}

pub fn rotation_x(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}

pub fn rotation_y(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

pub fn rotation_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
}

/// Area of a simple polygon (shoelace), absolute.
pub fn polygon_area(p: &[(f64, f64)]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a.0 * b.1 - b.0 * a.1
        })
        .sum::<f64>()
        .abs()
        / 2.0
}

/// The part of b's frame (in b's pixels) where `h_ab` puts photo a: a's frame mapped and
/// clipped to b's. When a corner of a goes behind b's camera, all of b's frame.
pub fn seen_in(h_ab: &Mat3, (wa, ha): (f64, f64), (wb, hb): (f64, f64)) -> Vec<(f64, f64)> {
    let frame = |w: f64, h: f64| vec![(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)];
    let corners: Option<Vec<_>> = frame(wa, ha)
        .into_iter()
        .map(|(x, y)| apply(h_ab, x, y))
        .collect();
    match corners {
        Some(c) => clip_convex(&c, &frame(wb, hb)),
        None => frame(wb, hb),
    }
}

/// How much larger, in area, the overlap of a and b is in b's pixels than in a's: above 1, b
/// sees it closer (finer) than a. None when `h_ab` puts nothing of a in b's frame.
pub fn overlap_scale(h_ab: &Mat3, a: (f64, f64), b: (f64, f64)) -> Option<f64> {
    let in_b = seen_in(h_ab, a, b);
    let h_ba = inverse(h_ab)?;
    let in_a: Option<Vec<_>> = in_b.iter().map(|&(x, y)| apply(&h_ba, x, y)).collect();
    let (area_b, area_a) = (polygon_area(&in_b), polygon_area(&in_a?));
    (in_b.len() >= 3 && area_a > 0.0 && area_b > 0.0).then(|| area_b / area_a)
}

/// Intersection of two convex polygons (Sutherland–Hodgman).
pub fn clip_convex(subject: &[(f64, f64)], clip: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let orientation = {
        let n = clip.len();
        (0..n)
            .map(|i| clip[i].0 * clip[(i + 1) % n].1 - clip[(i + 1) % n].0 * clip[i].1)
            .sum::<f64>()
            .signum()
    };
    let inside = |p: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        ((b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0)) * orientation >= 0.0
    };
    let cross = |p: (f64, f64), q: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        let (dx1, dy1) = (q.0 - p.0, q.1 - p.1);
        let (dx2, dy2) = (b.0 - a.0, b.1 - a.1);
        let denom = dx1 * dy2 - dy1 * dx2;
        if denom.abs() < 1e-12 {
            return p;
        }
        let t = ((a.0 - p.0) * dy2 - (a.1 - p.1) * dx2) / denom;
        (p.0 + t * dx1, p.1 + t * dy1)
    };
    let mut output = subject.to_vec();
    for i in 0..clip.len() {
        let (a, b) = (clip[i], clip[(i + 1) % clip.len()]);
        let input = std::mem::take(&mut output);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            match (inside(p, a, b), inside(q, a, b)) {
                (true, true) => output.push(q),
                (true, false) => output.push(cross(p, q, a, b)),
                (false, true) => {
                    output.push(cross(p, q, a, b));
                    output.push(q);
                }
                (false, false) => {}
            }
        }
        if output.is_empty() {
            break;
        }
    }
    output
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_undoes_a_homography() {
        let h = [[1.2, 0.1, 30.0], [-0.05, 0.9, -12.0], [1e-4, -2e-4, 1.0]];
        let inv = inverse(&h).unwrap();
        let (x, y) = apply(&h, 100.0, 250.0).unwrap();
        let (bx, by) = apply(&inv, x, y).unwrap();
        assert!((bx - 100.0).abs() < 1e-9 && (by - 250.0).abs() < 1e-9);
        let id = mul(&h, &inv);
        for (i, row) in id.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!((v - IDENTITY[i][j]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn overlap_of_squares() {
        let a = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)];
        let b = [(5.0, 5.0), (15.0, 5.0), (15.0, 15.0), (5.0, 15.0)];
        assert!((polygon_area(&clip_convex(&a, &b)) - 25.0).abs() < 1e-9);
        let far = [(50.0, 50.0), (60.0, 50.0), (60.0, 60.0)];
        assert_eq!(polygon_area(&clip_convex(&a, &far)), 0.0);
    }

    #[test]
    fn overlap_scale_is_the_area_ratio_where_the_photos_overlap() {
        let (a, b) = ((100.0, 100.0), (100.0, 100.0));
        // b sees a twice as close, shifted: a's quarter near the origin fills b's frame.
        let zoom = [[2.0, 0.0, -10.0], [0.0, 2.0, -10.0], [0.0, 0.0, 1.0]];
        assert!((overlap_scale(&zoom, a, b).unwrap() - 4.0).abs() < 1e-9);
        let inv = inverse(&zoom).unwrap();
        assert!((overlap_scale(&inv, b, a).unwrap() - 0.25).abs() < 1e-9);
        // Where it lands in b's frame: the part of a, clipped.
        let seen = seen_in(&zoom, a, b);
        assert!((polygon_area(&seen) - 100.0 * 100.0).abs() < 1e-6);
        // Nothing of a in b: no scale.
        let away = [[1.0, 0.0, 500.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(overlap_scale(&away, a, b), None);
    }
}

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
}

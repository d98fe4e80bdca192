//! Pinhole cameras looking at the wall plane z = 0 (surface pixels), from z < 0.

use trestle_vision::geometry::{apply, inverse, mul, Mat3};

/// Where a camera stands: the point it aims at, how far, tilted `tilt` from the wall's
/// normal towards `azimuth`, turned `roll` about its optical axis (radians).
#[derive(Debug, Clone, Copy)]
pub struct View {
    pub target: (f64, f64),
    pub distance: f64,
    pub tilt: f64,
    pub azimuth: f64,
    pub roll: f64,
}

#[derive(Debug, Clone)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub focal: f64,
    /// World to camera; rows are the camera axes.
    pub rotation: Mat3,
    pub centre: [f64; 3],
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

impl Camera {
    /// Surface point -> photo pixel.
    pub fn surface_to_photo(&self) -> Mat3 {
        let k = [
            [self.focal, 0.0, f64::from(self.width) / 2.0],
            [0.0, self.focal, f64::from(self.height) / 2.0],
            [0.0, 0.0, 1.0],
        ];
        let c = self.centre;
        let m = [[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, -c[2]]];
        mul(&k, &mul(&self.rotation, &m))
    }

    pub fn photo_to_surface(&self) -> Mat3 {
        inverse(&self.surface_to_photo())
            .expect("a camera off the plane has an invertible homography")
    }

    /// Looks at `view.target` on the wall from `view.distance`.
    pub fn look_at(width: u32, height: u32, focal: f64, view: View) -> Self {
        let View {
            target,
            distance,
            tilt,
            azimuth,
            roll,
        } = view;
        let dir = [
            tilt.sin() * azimuth.cos(),
            tilt.sin() * azimuth.sin(),
            -tilt.cos(),
        ];
        let centre = [
            target.0 + distance * dir[0],
            target.1 + distance * dir[1],
            distance * dir[2],
        ];
        let z = normalize([target.0 - centre[0], target.1 - centre[1], -centre[2]]);
        let (s, c) = roll.sin_cos();
        let hint = [c, s, 0.0];
        let x = normalize({
            let d = hint[0] * z[0] + hint[1] * z[1] + hint[2] * z[2];
            [hint[0] - d * z[0], hint[1] - d * z[1], hint[2] - d * z[2]]
        });
        let y = cross(z, x);
        Self {
            width,
            height,
            focal,
            rotation: [x, y, z],
            centre,
        }
    }

    /// The photo's corners on the wall.
    pub fn footprint(&self) -> Vec<(f64, f64)> {
        let h = self.photo_to_surface();
        let (w, ht) = (f64::from(self.width), f64::from(self.height));
        [(0.0, 0.0), (w, 0.0), (w, ht), (0.0, ht)]
            .iter()
            .filter_map(|&(x, y)| apply(&h, x, y))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_straight_view_centres_its_target() {
        let cam = Camera::look_at(
            2000,
            1500,
            2500.0,
            View {
                target: (5000.0, 3000.0),
                distance: 3000.0,
                tilt: 0.0,
                azimuth: 0.0,
                roll: 0.0,
            },
        );
        let (u, v) = apply(&cam.surface_to_photo(), 5000.0, 3000.0).unwrap();
        assert!((u - 1000.0).abs() < 1e-6 && (v - 750.0).abs() < 1e-6);
        // 2000 px across at focal 2500 from 3000 away: 2400 surface px.
        let f = cam.footprint();
        assert!(((f[1].0 - f[0].0) - 2400.0).abs() < 1e-6);
        let (x, y) = apply(&cam.photo_to_surface(), 1000.0, 750.0).unwrap();
        assert!((x - 5000.0).abs() < 1e-6 && (y - 3000.0).abs() < 1e-6);
    }

    #[test]
    fn an_oblique_view_still_sees_its_target() {
        let cam = Camera::look_at(
            2000,
            1500,
            2500.0,
            View {
                target: (1000.0, 1000.0),
                distance: 2000.0,
                tilt: 0.7,
                azimuth: 1.0,
                roll: 0.2,
            },
        );
        let (u, v) = apply(&cam.surface_to_photo(), 1000.0, 1000.0).unwrap();
        assert!((u - 1000.0).abs() < 1e-6 && (v - 750.0).abs() < 1e-6);
    }
}

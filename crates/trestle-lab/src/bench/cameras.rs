//! A bench input made from real photos with known cameras (the Strecha `*.camera` files of
//! ../shared/data/strecha): which pairs truly overlap is worked out from the cameras, so
//! retrieval is scored on real photos of real (not planar) scenes.
//!
//! A camera file holds K (3 rows), distortion (1 row), R (3 rows, camera to world), the centre C
//! and the image size. For each scene (a folder of `images/` and `gt_dense_cameras/`) the photos
//! are cut by one plane: through the point the cameras' optical axes pass closest to, facing the
//! mean viewing direction. A photo's footprint is where its corner rays meet that plane, and a
//! pair overlaps by the shared area over the smaller footprint, the rule `trestle-lab simulate` uses.
//! Photos of different scenes never overlap.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::eval::{OverlapPair, OverlapTruth};
use trestle_core::coco::{CocoFile, CocoImage};
use trestle_vision::geometry::{clip_convex, polygon_area};

type V3 = [f64; 3];

#[derive(Debug, Clone)]
pub struct CameraFile {
    pub k: [[f64; 3]; 3],
    /// Camera to world.
    pub r: [[f64; 3]; 3],
    pub c: V3,
    pub width: u32,
    pub height: u32,
}

pub fn parse(text: &str) -> anyhow::Result<CameraFile> {
    let rows: Vec<Vec<f64>> = text
        .lines()
        .map(|l| {
            l.split_whitespace()
                .map(str::parse::<f64>)
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<Vec<_>, _>>()
        .context("a camera file holds numbers only")?
        .into_iter()
        .filter(|r| !r.is_empty())
        .collect();
    anyhow::ensure!(
        rows.len() >= 9,
        "a camera file has 9 rows, not {}",
        rows.len()
    );
    let row3 = |i: usize| -> anyhow::Result<V3> {
        let r = &rows[i];
        anyhow::ensure!(r.len() >= 3, "row {} has {} numbers, not 3", i + 1, r.len());
        Ok([r[0], r[1], r[2]])
    };
    let size = &rows[8];
    anyhow::ensure!(size.len() >= 2, "the last row is the image size");
    Ok(CameraFile {
        k: [row3(0)?, row3(1)?, row3(2)?],
        r: [row3(4)?, row3(5)?, row3(6)?],
        c: row3(7)?,
        width: size[0] as u32,
        height: size[1] as u32,
    })
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn norm(a: V3) -> V3 {
    scale(a, 1.0 / dot(a, a).sqrt())
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

impl CameraFile {
    /// The world direction of the ray through pixel (u, v): R K⁻¹ (u, v, 1).
    fn ray(&self, u: f64, v: f64) -> V3 {
        let k = &self.k;
        // K is upper triangular: back-substitute.
        let y = (v - k[1][2]) / k[1][1];
        let x = (u - k[0][2] - k[0][1] * y) / k[0][0];
        let d = [x, y, 1.0];
        let r = &self.r;
        norm([dot(r[0], d), dot(r[1], d), dot(r[2], d)])
    }

    fn axis(&self) -> V3 {
        self.ray(self.k[0][2], self.k[1][2])
    }
}

/// The point nearest (least squares) to every camera's optical axis.
fn nearest_to_axes(cams: &[CameraFile]) -> Option<V3> {
    let mut a = [[0.0; 3]; 3];
    let mut b = [0.0; 3];
    for cam in cams {
        let d = cam.axis();
        for i in 0..3 {
            for j in 0..3 {
                let m = f64::from(u8::from(i == j)) - d[i] * d[j];
                a[i][j] += m;
                b[i] += m * cam.c[j];
            }
        }
    }
    let inv = trestle_vision::geometry::inverse(&a)?;
    Some([dot(inv[0], b), dot(inv[1], b), dot(inv[2], b)])
}

/// Each photo's footprint on the scene plane, in the plane's own 2D coordinates; None where a
/// corner ray misses the plane.
pub fn footprints(cams: &[CameraFile]) -> Vec<Option<Vec<(f64, f64)>>> {
    let Some(origin) = nearest_to_axes(cams) else {
        return vec![None; cams.len()];
    };
    let mean = cams
        .iter()
        .map(CameraFile::axis)
        .fold([0.0; 3], |s, d| [s[0] + d[0], s[1] + d[1], s[2] + d[2]]);
    let n = norm(mean);
    let helper = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let e1 = norm(cross(n, helper));
    let e2 = cross(n, e1);
    cams.iter()
        .map(|cam| {
            let (w, h) = (f64::from(cam.width), f64::from(cam.height));
            [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)]
                .iter()
                .map(|&(u, v)| {
                    let d = cam.ray(u, v);
                    let along = dot(n, d);
                    let t = dot(n, sub(origin, cam.c)) / along;
                    if along.abs() < 1e-9 || !t.is_finite() || t <= 0.0 {
                        return None;
                    }
                    let p = sub(
                        [
                            cam.c[0] + t * d[0],
                            cam.c[1] + t * d[1],
                            cam.c[2] + t * d[2],
                        ],
                        origin,
                    );
                    Some((dot(p, e1), dot(p, e2)))
                })
                .collect()
        })
        .collect()
}

/// Shared area over the smaller footprint.
pub fn overlap(a: &[(f64, f64)], b: &[(f64, f64)]) -> f64 {
    let (aa, ab) = (polygon_area(a), polygon_area(b));
    if aa <= 0.0 || ab <= 0.0 {
        return 0.0;
    }
    polygon_area(&clip_convex(a, b)) / aa.min(ab)
}

/// Writes a bench input for the scenes under `root` into `out`: `photos/` (links named
/// `<scene>_<photo>`), `truth.json` (the images, no annotations), `overlaps.json` and
/// `surveys.json` (one survey of every photo). Returns (photos, true overlaps).
pub fn prepare(root: &Path, out: &Path, min_overlap: f64) -> anyhow::Result<(usize, usize)> {
    let mut scenes: Vec<PathBuf> = std::fs::read_dir(root)
        .with_context(|| format!("reading {}", root.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("gt_dense_cameras").is_dir() && p.join("images").is_dir())
        .collect();
    scenes.sort();
    anyhow::ensure!(
        !scenes.is_empty(),
        "no scene (images/ beside gt_dense_cameras/) under {}",
        root.display()
    );
    let photos_dir = super::fresh_photos_dir(out)?;
    let mut truth = CocoFile {
        categories: trestle_core::coco::truth_categories(),
        ..CocoFile::default()
    };
    let mut overlaps = OverlapTruth::default();
    for scene in &scenes {
        let name = scene
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("scene")
            .to_string();
        let mut files: Vec<PathBuf> = std::fs::read_dir(scene.join("gt_dense_cameras"))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "camera"))
            .collect();
        files.sort();
        let mut cams = Vec::new();
        let mut names = Vec::new();
        for f in &files {
            let photo_name = f
                .file_stem()
                .and_then(|s| s.to_str())
                .context("camera file name")?
                .to_string();
            let photo = scene.join("images").join(&photo_name);
            if !photo.is_file() {
                continue;
            }
            let cam = parse(&std::fs::read_to_string(f)?)
                .with_context(|| format!("parsing {}", f.display()))?;
            let linked = format!("{name}_{photo_name}");
            std::os::unix::fs::symlink(std::fs::canonicalize(&photo)?, photos_dir.join(&linked))?;
            truth.images.push(CocoImage {
                id: truth.images.len() as i64 + 1,
                file_name: linked.clone(),
                width: cam.width,
                height: cam.height,
            });
            names.push(linked);
            cams.push(cam);
        }
        let prints = footprints(&cams);
        for i in 0..cams.len() {
            for j in i + 1..cams.len() {
                if let (Some(a), Some(b)) = (&prints[i], &prints[j]) {
                    let f = overlap(a, b);
                    if f >= min_overlap {
                        overlaps.pairs.push(OverlapPair {
                            a: names[i].clone(),
                            b: names[j].clone(),
                            overlap: (f * 1000.0).round() / 1000.0,
                        });
                    }
                }
            }
        }
    }
    super::write_input(
        out,
        &truth,
        &overlaps,
        "cameras",
        ("Strecha facades", "2008-06-01", "manual"),
    )?;
    Ok((truth.images.len(), overlaps.pairs.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at `c` looking along +z (R = identity), 1000 px focal, 800×600.
    fn cam(c: V3) -> CameraFile {
        CameraFile {
            k: [[1000.0, 0.0, 400.0], [0.0, 1000.0, 300.0], [0.0, 0.0, 1.0]],
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            c,
            width: 800,
            height: 600,
        }
    }

    #[test]
    fn parses_a_strecha_camera() {
        let text = "2759.48 0 1520.69 \n0 2764.16 1006.81 \n0 0 1 \n0 0 0\n0.928942 0.000956298 0.370223 \n0.370116 -0.0265758 -0.928605 \n0.00895096 0.999646 -0.0250414 \n-19.6309 -3.81958 -0.00781603 \n3072 2048\n";
        let c = parse(text).unwrap();
        assert_eq!((c.width, c.height), (3072, 2048));
        assert_eq!(c.c, [-19.6309, -3.81958, -0.00781603]);
        assert_eq!(c.r[1][2], -0.928605);
        // The principal point's ray is R's third column.
        let axis = c.axis();
        assert!((axis[0] - 0.370223).abs() < 1e-4 && (axis[2] + 0.0250414).abs() < 1e-4);
        assert!(parse("1 2 3\n").is_err());
    }

    #[test]
    fn converging_cameras_overlap_and_diverging_ones_do_not() {
        // Two cameras 2 apart whose axes meet 10 ahead: the plane is there, and they overlap.
        let mut a = cam([0.0, 0.0, 0.0]);
        let mut b = cam([2.0, 0.0, 0.0]);
        // Turn b by atan(2/10) towards a so the axes meet at (0, 0, 10).
        let th = (2.0f64 / 10.0).atan();
        b.r = [
            [th.cos(), 0.0, -th.sin()],
            [0.0, 1.0, 0.0],
            [th.sin(), 0.0, th.cos()],
        ];
        let prints = footprints(&[a.clone(), b.clone()]);
        let (pa, pb) = (prints[0].clone().unwrap(), prints[1].clone().unwrap());
        let f = overlap(&pa, &pb);
        assert!(f > 0.5 && f <= 1.0, "converging cameras overlap: {f}");
        // Far apart and turned away from each other (a left, b right), they do not.
        a.r = b.r;
        b.r = [
            [th.cos(), 0.0, th.sin()],
            [0.0, 1.0, 0.0],
            [-th.sin(), 0.0, th.cos()],
        ];
        a.c = [-40.0, 0.0, 0.0];
        b.c = [40.0, 0.0, 0.0];
        let prints = footprints(&[a, b]);
        if let (Some(pa), Some(pb)) = (&prints[0], &prints[1]) {
            assert!(overlap(pa, pb) < 0.05);
        }
        // A square against itself overlaps fully; against a shifted copy by the shared part.
        let sq = vec![(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)];
        let shifted: Vec<_> = sq.iter().map(|&(x, y)| (x + 1.0, y)).collect();
        assert!((overlap(&sq, &sq) - 1.0).abs() < 1e-9);
        assert!((overlap(&sq, &shifted) - 0.5).abs() < 1e-9);
    }

    #[test]
    fn strecha_overlaps_stay_within_scenes() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/strecha");
        if !root.exists() {
            eprintln!("skipping: {} is absent", root.display());
            return;
        }
        let out = tempfile::tempdir().unwrap();
        let (photos, pairs) = prepare(&root, out.path(), 0.15).unwrap();
        assert_eq!(photos, 19);
        let truth: OverlapTruth =
            serde_json::from_slice(&std::fs::read(out.path().join("overlaps.json")).unwrap())
                .unwrap();
        assert_eq!(truth.pairs.len(), pairs);
        assert!(pairs > 0);
        for p in &truth.pairs {
            let scene = |n: &str| n.split('_').next().unwrap().to_string();
            assert_eq!(scene(&p.a), scene(&p.b));
        }
        // Neighbouring photos of a sequence overlap.
        assert!(truth
            .pairs
            .iter()
            .any(|p| p.a == "fountain-P11_0004.jpg" && p.b == "fountain-P11_0005.jpg"));
    }
}

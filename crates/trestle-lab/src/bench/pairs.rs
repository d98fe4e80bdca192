//! A bench input made from real labelled photos whose true overlaps are known as homographies
//! (`trestle-lab bench --pairs`): the pair list that `models/training/uav75_pairs.py search` writes
//! for uav75 (docs/bench/uav75-pairs.json), so chains are scored on real photos as shot.
//!
//! Each photo's labelled cracks are those [`CrackCounts`](crate::eval::CrackCounts) counts
//! (components of the label after a 7x7 dilation, at least 30 labelled pixels); each becomes one
//! truth annotation of its labelled pixels. Over each kept pair, two cracks are one defect when
//! both agree under the homography: at least [`MIN_SHARED`] labelled pixels of each, carried
//! into the other photo, land within [`TOLERANCE_PX`] (times the pair's enlargement, when it
//! enlarges) of the other. Those pairs are the truth's `defect_pairs`; defect ids join them
//! (union-find). The kept pairs are the true overlaps.

use std::collections::BTreeSet;
use std::path::Path;

use anyhow::Context;
use serde::Deserialize;

use crate::eval::{labelled_cracks, OverlapPair, OverlapTruth};
use trestle_core::coco::{CocoAnnotation, CocoFile, CocoImage, Mask, Segmentation};
use trestle_vision::geometry::{apply, det, inverse, Mat3};

/// Labelled pixels of each crack that must land on the other's (each way) for one defect.
pub const MIN_SHARED: usize = 10;
/// How near a carried labelled pixel must land to the other photo's label, px.
pub const TOLERANCE_PX: f64 = 4.0;

#[derive(Debug, Deserialize)]
pub struct PairList {
    pub photos: Vec<ListedPhoto>,
    pub candidates: Vec<Candidate>,
}

#[derive(Debug, Deserialize)]
pub struct ListedPhoto {
    pub name: String,
    /// Relative to the data root.
    pub photo: String,
    pub label: String,
}

#[derive(Debug, Deserialize)]
pub struct Candidate {
    pub a: String,
    pub b: String,
    /// Maps a's pixels onto b's.
    pub homography: Mat3,
    #[serde(default)]
    pub overlap: f64,
    pub kept: bool,
}

/// One photo's labelled cracks: each crack's labelled pixels, and per pixel its crack (1-based).
struct Labelled {
    width: u32,
    height: u32,
    cracks: Vec<Vec<(u32, u32)>>,
    /// Per pixel, its labelled crack (0: none, or not a labelled pixel).
    crack_at: Vec<usize>,
}

fn labelled(label: &Path) -> anyhow::Result<Labelled> {
    let raw = image::open(label)
        .with_context(|| format!("decoding {}", label.display()))?
        .to_rgb8();
    let (width, height) = raw.dimensions();
    // As `simulate --source` reads masks: red at least 250 (uav75 marks planking 204).
    let truth: Vec<u8> = raw.pixels().map(|p| u8::from(p[0] >= 250)).collect();
    let (component, n) = labelled_cracks(&truth, width as usize);
    let mut cracks = vec![Vec::new(); n];
    let mut crack_at = vec![0; component.len()];
    for (i, (&c, &t)) in component.iter().zip(&truth).enumerate() {
        if c > 0 && t != 0 {
            cracks[c - 1].push((i as u32 % width, i as u32 / width));
            crack_at[i] = c;
        }
    }
    Ok(Labelled {
        width,
        height,
        cracks,
        crack_at,
    })
}

/// How many labelled pixels of each crack of `a`, carried by `h` into `b`, land within `tol` of
/// each crack of `b`: `[crack of a][crack of b]`.
fn carried(a: &Labelled, b: &Labelled, h: &Mat3, tol: f64) -> Vec<Vec<usize>> {
    let r = tol.ceil() as i64;
    let mut out = vec![vec![0usize; b.cracks.len()]; a.cracks.len()];
    for (ka, pixels) in a.cracks.iter().enumerate() {
        for &(x, y) in pixels {
            let Some((bx, by)) = apply(h, f64::from(x), f64::from(y)) else {
                continue;
            };
            let (cx, cy) = (bx.round() as i64, by.round() as i64);
            let mut near: BTreeSet<usize> = BTreeSet::new();
            for dy in -r..=r {
                for dx in -r..=r {
                    let (nx, ny) = (cx + dx, cy + dy);
                    if nx < 0 || ny < 0 || nx >= i64::from(b.width) || ny >= i64::from(b.height) {
                        continue;
                    }
                    if ((nx as f64 - bx).powi(2) + (ny as f64 - by).powi(2)).sqrt() > tol {
                        continue;
                    }
                    let c = b.crack_at[(ny * i64::from(b.width) + nx) as usize];
                    if c > 0 {
                        near.insert(c - 1);
                    }
                }
            }
            for kb in near {
                out[ka][kb] += 1;
            }
        }
    }
    out
}

/// Writes the bench folder (photos/ as links, truth.json, overlaps.json, surveys.json) for the
/// pair list `list`, its photos under `root`: the photos, defects (seen in two or more photos)
/// and true overlaps.
pub fn prepare(list: &Path, root: &Path, out: &Path) -> anyhow::Result<(usize, usize, usize)> {
    let list: PairList = serde_json::from_slice(
        &std::fs::read(list).with_context(|| format!("reading {}", list.display()))?,
    )
    .with_context(|| format!("{}: not a pair list", list.display()))?;
    let photos_dir = super::fresh_photos_dir(out)?;
    let mut truth = CocoFile {
        categories: trestle_core::coco::truth_categories(),
        ..CocoFile::default()
    };
    let mut labels = Vec::new();
    // (photo, crack) -> annotation id.
    let mut first_id = Vec::new();
    for (i, p) in list.photos.iter().enumerate() {
        let photo = root.join(&p.photo);
        anyhow::ensure!(photo.is_file(), "{}: listed but missing", photo.display());
        let l = labelled(&root.join(&p.label))?;
        let ext = photo.extension().and_then(|e| e.to_str()).unwrap_or("jpg");
        let file_name = format!("{}.{ext}", p.name);
        std::os::unix::fs::symlink(std::fs::canonicalize(&photo)?, photos_dir.join(&file_name))?;
        truth.images.push(CocoImage {
            id: i as i64 + 1,
            file_name,
            width: l.width,
            height: l.height,
        });
        first_id.push(truth.annotations.len() as i64 + 1);
        for pixels in &l.cracks {
            let mut mask = Mask::new(l.width, l.height)?;
            for &(x, y) in pixels {
                mask.set(x, y);
            }
            let [x, y, w, h] = mask.bbox().context("a labelled crack has pixels")?;
            truth.annotations.push(CocoAnnotation {
                id: truth.annotations.len() as i64 + 1,
                image_id: i as i64 + 1,
                category_id: 1,
                bbox: Some([f64::from(x), f64::from(y), f64::from(w), f64::from(h)]),
                segmentation: Segmentation::Rle {
                    size: [l.height, l.width],
                    counts: mask.to_rle(),
                },
                defect_id: None,
                score: None,
                iscrowd: 0,
            });
        }
        labels.push(l);
    }
    let index = |name: &str| {
        list.photos
            .iter()
            .position(|p| p.name == name)
            .with_context(|| format!("pair names {name}, which the list does not"))
    };
    let mut joined = trestle_core::chains::Joined::new(truth.annotations.len());
    let mut pairs = Vec::new();
    let mut overlaps = OverlapTruth::default();
    for c in list.candidates.iter().filter(|c| c.kept) {
        let (ia, ib) = (index(&c.a)?, index(&c.b)?);
        let back = inverse(&c.homography).context("a kept homography is invertible")?;
        let scale = det(&c.homography).abs().sqrt();
        let ab = carried(
            &labels[ia],
            &labels[ib],
            &c.homography,
            TOLERANCE_PX * scale.max(1.0),
        );
        let ba = carried(
            &labels[ib],
            &labels[ia],
            &back,
            TOLERANCE_PX * (1.0 / scale).max(1.0),
        );
        for (ka, row) in ab.iter().enumerate() {
            for (kb, &n) in row.iter().enumerate() {
                if n >= MIN_SHARED && ba[kb][ka] >= MIN_SHARED {
                    let (x, y) = (first_id[ia] + ka as i64, first_id[ib] + kb as i64);
                    pairs.push((x.min(y), x.max(y)));
                    joined.join(x as usize - 1, y as usize - 1);
                }
            }
        }
        overlaps.pairs.push(OverlapPair {
            a: truth.images[ia].file_name.clone(),
            b: truth.images[ib].file_name.clone(),
            overlap: c.overlap,
        });
    }
    let mut defect_of = std::collections::HashMap::new();
    for k in 0..truth.annotations.len() {
        let root = joined.root(k);
        let next = defect_of.len() as i64 + 1;
        truth.annotations[k].defect_id = Some(*defect_of.entry(root).or_insert(next));
    }
    let mut photos_of: std::collections::HashMap<i64, BTreeSet<i64>> = Default::default();
    for a in &truth.annotations {
        photos_of
            .entry(a.defect_id.unwrap_or(0))
            .or_default()
            .insert(a.image_id);
    }
    let defects = photos_of.values().filter(|p| p.len() >= 2).count();
    pairs.sort_unstable();
    pairs.dedup();
    truth.defect_pairs = Some(pairs);
    super::write_input(
        out,
        &truth,
        &overlaps,
        "pairs",
        ("Real photos", "2019-06-01", "uav"),
    )?;
    Ok((truth.images.len(), defects, overlaps.pairs.len()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A 200×150 label with a crack (red 255) along each listed row, x 20..180, and planking
    /// (red 204) along row 140.
    fn label(rows: &[u32]) -> image::RgbImage {
        image::RgbImage::from_fn(200, 150, |x, y| {
            if rows.contains(&y) && (20..180).contains(&x) {
                image::Rgb([255, 0, 0])
            } else if y == 140 {
                image::Rgb([204, 0, 0])
            } else {
                image::Rgb([0, 0, 0])
            }
        })
    }

    #[test]
    fn cracks_that_agree_under_a_pairs_homography_are_one_defect() {
        let root = tempfile::tempdir().unwrap();
        for (name, rows) in [("a", vec![30, 90]), ("b", vec![50]), ("c", vec![60])] {
            image::RgbImage::new(200, 150)
                .save(root.path().join(format!("{name}.jpg")))
                .unwrap();
            label(&rows)
                .save(root.path().join(format!("{name}.png")))
                .unwrap();
        }
        // b is a moved 40 px up: a's row 90 is b's row 50; a's row 30 falls outside b. c is
        // unrelated, and a rejected candidate links nothing.
        let photos: Vec<_> = ["a", "b", "c"]
            .map(|n| json!({"name": n, "photo": format!("{n}.jpg"), "label": format!("{n}.png")}))
            .to_vec();
        let list = json!({
            "photos": photos,
            "candidates": [
                {"a": "a", "b": "b", "homography": [[1, 0, 0], [0, 1, -40], [0, 0, 1]], "overlap": 0.73, "kept": true},
                {"a": "a", "b": "c", "homography": [[1, 0, 0], [0, 1, -30], [0, 0, 1]], "overlap": 0.8, "kept": false},
            ],
        });
        let file = root.path().join("pairs.json");
        std::fs::write(&file, serde_json::to_vec(&list).unwrap()).unwrap();
        let out = tempfile::tempdir().unwrap();
        let (photos, defects, overlaps) = prepare(&file, root.path(), out.path()).unwrap();
        assert_eq!((photos, defects, overlaps), (3, 1, 1));
        let truth: CocoFile =
            serde_json::from_slice(&std::fs::read(out.path().join("truth.json")).unwrap()).unwrap();
        // Four labelled cracks (planking is not one), each its labelled pixels.
        assert_eq!(truth.annotations.len(), 4);
        let row_of = |a: &CocoAnnotation| a.bbox.unwrap()[1] as u32;
        let find = |image: i64, row: u32| {
            truth
                .annotations
                .iter()
                .find(|a| a.image_id == image && row_of(a) == row)
                .unwrap()
        };
        let (a90, b50, a30, c60) = (find(1, 90), find(2, 50), find(1, 30), find(3, 60));
        assert_eq!(a90.bbox, Some([20.0, 90.0, 160.0, 1.0]));
        assert_eq!(a90.defect_id, b50.defect_id);
        let ids: BTreeSet<i64> = [a90, a30, c60]
            .iter()
            .map(|a| a.defect_id.unwrap())
            .collect();
        assert_eq!(
            ids.len(),
            3,
            "a's other crack and c's are defects of their own"
        );
        assert_eq!(truth.defect_pairs, Some(vec![(a90.id, b50.id)]));
        let overlaps: OverlapTruth =
            serde_json::from_slice(&std::fs::read(out.path().join("overlaps.json")).unwrap())
                .unwrap();
        assert_eq!(overlaps.pairs.len(), 1);
        assert_eq!(
            (overlaps.pairs[0].a.as_str(), overlaps.pairs[0].b.as_str()),
            ("a.jpg", "b.jpg")
        );
        assert!(out.path().join("photos/c.jpg").exists());

        // Moved 10 px more, a's crack misses b's by more than the tolerance: no defect pair.
        let mut off = list.clone();
        off["candidates"][0]["homography"] = json!([[1, 0, 0], [0, 1, -50], [0, 0, 1]]);
        std::fs::write(&file, serde_json::to_vec(&off).unwrap()).unwrap();
        let (_, defects, _) = prepare(&file, root.path(), out.path()).unwrap();
        assert_eq!(defects, 0);

        // A pair naming a photo the list lacks, or a listed photo that is missing, is an error.
        let mut bad = list.clone();
        bad["candidates"][0]["b"] = json!("z");
        std::fs::write(&file, serde_json::to_vec(&bad).unwrap()).unwrap();
        assert!(prepare(&file, root.path(), out.path()).is_err());
        std::fs::remove_file(root.path().join("c.jpg")).unwrap();
        std::fs::write(&file, serde_json::to_vec(&list).unwrap()).unwrap();
        let err = prepare(&file, root.path(), out.path()).unwrap_err();
        assert!(err.to_string().contains("c.jpg"), "{err}");
    }
}

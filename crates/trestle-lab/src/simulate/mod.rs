//! `trestle-lab simulate`: an inspection survey with exact truth. A procedural wall (concrete,
//! formwork joints, cracks that grow over the years, rulers as confusers) is photographed by
//! a UAV flying a lawn-mower pattern, or by hand from oblique viewpoints over several years.
//! Writes `photos/*.jpg`, `truth.json` (COCO with defect ids and defect_pairs),
//! `overlaps.json` (true overlapping pairs) and `surveys.json` (which photo belongs to which survey).

pub mod camera;
mod plan;
pub mod render;
pub mod source;
pub mod surface;
#[cfg(test)]
mod tests;

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::eval::{OverlapPair, OverlapTruth};
use camera::{Camera, View};
pub use plan::*;
use render::Effects;
use surface::Scene;
use trestle_core::coco::{CocoAnnotation, CocoFile, CocoImage, Segmentation};
use trestle_vision::geometry::{apply, clip_convex, polygon_area};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// A drone flight: lawn-mower pattern, near-frontal views, small jitter.
    Uav,
    /// Hand-held photos over several years: oblique views, zoom, lighting changes, growth.
    Manual,
}

/// How `--source` photos are laid on the wall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// A grid of square cells, each photo resized to cover its cell and cropped to it.
    Grid,
    /// Each photo whole and at its own scale, side by side on a plain ground; UAV passes fly
    /// over each photo at one photo pixel per source pixel (the photo count follows).
    Native,
}

#[derive(Debug, Clone)]
pub struct Options {
    pub mode: Mode,
    pub out: PathBuf,
    pub photos: usize,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub forward_overlap: f64,
    pub side_overlap: f64,
    pub years: usize,
    /// Pairs sharing less than this fraction of the smaller footprint are not listed as overlaps.
    pub min_overlap: f64,
    /// Folders of real photos with crack masks to compose the wall from, or `.json` lists of
    /// them (paths relative to `source_root`); empty: procedural.
    pub source: Vec<PathBuf>,
    /// What the paths of a `.json` source list are relative to.
    pub source_root: PathBuf,
    /// The source photos' resolution (their mm per pixel) before they are resized onto the wall.
    pub source_mm_per_px: f64,
    pub layout: Layout,
    /// UAV over a native layout: how many passes, one survey a year each; passes after the
    /// first fly 1.25x closer, with more roll.
    pub passes: usize,
}

#[derive(Serialize)]
pub struct SourceUsed {
    pub folders: Vec<String>,
    pub photos_found: usize,
    pub photos_used: usize,
    /// How much each source photo was resized by to fill its cell of the wall.
    pub scale: f64,
    pub cracks: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Summary {
    pub photos: usize,
    pub annotations: usize,
    pub defects: usize,
    pub defect_pairs: usize,
    pub overlaps: usize,
}

const CRACK: i64 = 1;

const RULER: i64 = 3;

const YEAR0: i32 = 2024;

struct Seen {
    class: i64,
    defect_id: Option<i64>,
    rle: String,
    bbox: [u32; 4],
    /// Indices of the crack's path points inside the frame (for defect_pairs).
    visible: BTreeSet<usize>,
}

/// What a photo shows: its cracks and rulers, as truth annotations.
fn observe(scene: &Scene, shot: &Shot) -> Vec<Seen> {
    let cam = &shot.camera;
    let to_photo = cam.surface_to_photo();
    let (w, h) = (cam.width, cam.height);
    let inside = |p: Option<(f64, f64)>| {
        p.is_some_and(|(x, y)| {
            x >= 2.0 && y >= 2.0 && x < f64::from(w) - 2.0 && y < f64::from(h) - 2.0
        })
    };
    let mut seen = Vec::new();
    let mut raster = scene
        .composite
        .as_ref()
        .map(|c| render::label_masks(c, cam))
        .unwrap_or_default();
    for crack in &scene.cracks {
        let len = crack.length_by_year[shot.year].min(crack.points.len());
        let path = &crack.points[..len];
        let visible: BTreeSet<usize> = (0..len)
            .filter(|&k| inside(apply(&to_photo, path[k].0, path[k].1)))
            .collect();
        if visible.len() < 2 {
            continue;
        }
        let mask = match crack.label {
            Some(label) => match raster.remove(&label) {
                Some(mask) => mask,
                None => continue,
            },
            None => render::crack_mask(path, crack.width, &to_photo, w, h),
        };
        let Some(bbox) = mask.bbox() else { continue };
        if mask.area() < 20 {
            continue;
        }
        seen.push(Seen {
            class: CRACK,
            defect_id: Some(crack.defect_id),
            rle: mask.to_rle(),
            bbox,
            visible,
        });
    }
    for ruler in &scene.rulers {
        if let Some(mask) = render::polygon_mask(&ruler.corners, &to_photo, w, h) {
            if let Some(bbox) = mask.bbox().filter(|_| mask.area() >= 100) {
                seen.push(Seen {
                    class: RULER,
                    defect_id: None,
                    rle: mask.to_rle(),
                    bbox,
                    visible: BTreeSet::new(),
                });
            }
        }
    }
    seen
}

fn gps(scene: &Scene, cam: &Camera) -> (f64, f64, f64) {
    let (lat0, lon0) = (47.0f64, 8.0f64);
    let m = scene.mm_per_px / 1000.0;
    let east = cam.centre[0] * m;
    let north = -cam.centre[2] * m;
    let lat = lat0 + north / 110_540.0;
    let lon = lon0 + east / (111_320.0 * lat0.to_radians().cos());
    (
        lat,
        lon,
        400.0 + (f64::from(scene.height) - cam.centre[1]) * m,
    )
}

pub fn run(opts: &Options) -> anyhow::Result<Summary> {
    let mut rng = StdRng::seed_from_u64(opts.seed);
    let (scene, used, shots, surveys) = match opts.mode {
        Mode::Uav => plan_uav(opts, &mut rng)?,
        Mode::Manual => plan_manual(opts, &mut rng)?,
    };
    let photo_dir = opts.out.join("photos");
    std::fs::create_dir_all(&photo_dir)?;
    let years: BTreeSet<usize> = shots.iter().map(|s| s.year).collect();
    let results: Mutex<HashMap<usize, Vec<Seen>>> = Mutex::new(HashMap::new());
    for year in years {
        let wall = scene.render(year);
        let todo: Vec<usize> = (0..shots.len())
            .filter(|&i| shots[i].year == year)
            .collect();
        let next = AtomicUsize::new(0);
        let failure: Mutex<Option<std::io::Error>> = Mutex::new(None);
        std::thread::scope(|s| {
            for _ in 0..trestle_core::machine::cores().max(1) {
                let (todo, next, wall, shots, scene, results, failure, photo_dir) = (
                    &todo, &next, &wall, &shots, &scene, &results, &failure, &photo_dir,
                );
                s.spawn(move || loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&i) = todo.get(k) else { break };
                    let shot = &shots[i];
                    let mut shot_rng =
                        StdRng::seed_from_u64(opts.seed.wrapping_mul(31).wrapping_add(i as u64));
                    let img = render::photo(wall, &shot.camera, &shot.effects, &mut shot_rng);
                    let (lat, lon, alt) = gps(scene, &shot.camera);
                    let jpeg = render::with_exif(
                        &render::encode_jpeg(&img, shot.effects.jpeg_quality),
                        &shot.captured,
                        lat,
                        lon,
                        alt,
                    );
                    if let Err(e) = std::fs::write(photo_dir.join(&shot.file_name), jpeg) {
                        *failure.lock().unwrap_or_else(|e| e.into_inner()) = Some(e);
                        break;
                    }
                    let seen = observe(scene, shot);
                    results
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .insert(i, seen);
                });
            }
        });
        if let Some(e) = failure.into_inner().unwrap_or_else(|e| e.into_inner()) {
            return Err(e.into());
        }
    }
    let results = results.into_inner().unwrap_or_else(|e| e.into_inner());
    write_truth(opts, &scene, &shots, (surveys, used), results)
}

fn write_truth(
    opts: &Options,
    scene: &Scene,
    shots: &[Shot],
    (surveys, source): (Vec<SurveyPlan>, Option<SourceUsed>),
    results: HashMap<usize, Vec<Seen>>,
) -> anyhow::Result<Summary> {
    let mut truth = CocoFile {
        categories: trestle_core::coco::truth_categories(),
        ..CocoFile::default()
    };
    // (defect id) -> [(annotation id, visible path points)]
    let mut occurrences: HashMap<i64, Vec<(i64, usize, BTreeSet<usize>)>> = HashMap::new();
    let mut next_id = 1;
    for (i, shot) in shots.iter().enumerate() {
        let image_id = i as i64 + 1;
        truth.images.push(CocoImage {
            id: image_id,
            file_name: shot.file_name.clone(),
            width: shot.camera.width,
            height: shot.camera.height,
        });
        for seen in results.get(&i).into_iter().flatten() {
            let id = next_id;
            next_id += 1;
            let [x, y, w, h] = seen.bbox;
            truth.annotations.push(CocoAnnotation {
                id,
                image_id,
                category_id: seen.class,
                bbox: Some([f64::from(x), f64::from(y), f64::from(w), f64::from(h)]),
                segmentation: Segmentation::Rle {
                    size: [shot.camera.height, shot.camera.width],
                    counts: seen.rle.clone(),
                },
                defect_id: seen.defect_id,
                score: None,
                iscrowd: 0,
            });
            if let Some(d) = seen.defect_id {
                occurrences
                    .entry(d)
                    .or_default()
                    .push((id, i, seen.visible.clone()));
            }
        }
    }
    // Two occurrences share a visible part when at least 3 path points (~18 px) are in both frames.
    let mut pairs = Vec::new();
    for occ in occurrences.values() {
        for (a, (ida, ia, va)) in occ.iter().enumerate() {
            for (idb, ib, vb) in &occ[a + 1..] {
                if ia != ib && va.intersection(vb).count() >= 3 {
                    pairs.push((*ida, *idb));
                }
            }
        }
    }
    pairs.sort_unstable();
    let defects = occurrences.values().filter(|o| o.len() >= 2).count();
    let pair_count = pairs.len();
    truth.defect_pairs = Some(pairs);

    let footprints: Vec<Vec<(f64, f64)>> = shots.iter().map(|s| s.camera.footprint()).collect();
    let mut overlaps = OverlapTruth::default();
    for i in 0..shots.len() {
        for j in i + 1..shots.len() {
            let (a, b) = (&footprints[i], &footprints[j]);
            if a.len() < 4 || b.len() < 4 {
                continue;
            }
            let shared = polygon_area(&clip_convex(a, b));
            let fraction = shared / polygon_area(a).min(polygon_area(b));
            if fraction >= opts.min_overlap {
                overlaps.pairs.push(OverlapPair {
                    a: shots[i].file_name.clone(),
                    b: shots[j].file_name.clone(),
                    overlap: (fraction * 1000.0).round() / 1000.0,
                });
            }
        }
    }
    let summary = Summary {
        photos: shots.len(),
        annotations: truth.annotations.len(),
        defects,
        defect_pairs: pair_count,
        overlaps: overlaps.pairs.len(),
    };
    write_json(&opts.out.join("truth.json"), &truth)?;
    write_json(&opts.out.join("overlaps.json"), &overlaps)?;
    write_json(
        &opts.out.join("surveys.json"),
        &Plan {
            mode: opts.mode,
            seed: opts.seed,
            mm_per_px: scene.mm_per_px,
            surveys,
            source,
        },
    )?;
    Ok(summary)
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    std::fs::write(path, serde_json::to_vec(value)?)?;
    Ok(())
}

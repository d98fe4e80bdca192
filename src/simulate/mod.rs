//! `trestle simulate`: an inspection survey with exact truth. A procedural wall (concrete,
//! formwork joints, cracks that grow over the years, rulers as confusers) is photographed by
//! a UAV flying a lawn-mower pattern, or by hand from oblique viewpoints over several years.
//! Writes `photos/*.jpg`, `truth.json` (COCO with defect ids and defect_pairs),
//! `overlaps.json` (true overlapping pairs) and `surveys.json` (which photo belongs to which survey).

pub mod camera;
pub mod render;
pub mod source;
pub mod surface;

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::coco::{CocoAnnotation, CocoFile, CocoImage, Segmentation};
use crate::eval::{OverlapPair, OverlapTruth};
use crate::vision::geometry::{apply, clip_convex, polygon_area};
use camera::{Camera, View};
use render::Effects;
use surface::Scene;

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

struct Shot {
    file_name: String,
    year: usize,
    camera: Camera,
    effects: Effects,
    captured: String,
}

#[derive(Serialize)]
pub struct SurveyPlan {
    pub name: String,
    pub captured_on: String,
    pub source: String,
    pub photos: Vec<String>,
}

#[derive(Serialize)]
pub struct Plan {
    pub mode: Mode,
    pub seed: u64,
    pub mm_per_px: f64,
    pub surveys: Vec<SurveyPlan>,
    /// Where the wall came from when it was composed from real photos.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<SourceUsed>,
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

fn effects(rng: &mut StdRng, mode: Mode, year: usize) -> Effects {
    match mode {
        Mode::Uav => Effects {
            gain: rng.gen_range(0.93..1.07),
            white_balance: [rng.gen_range(0.97..1.03), 1.0, rng.gen_range(0.97..1.03)],
            noise_sigma: 2.0,
            blur: rng.gen_range(0..=2),
            shadow: None,
            jpeg_quality: 90,
        },
        Mode::Manual => {
            let base_gain = [1.0, 0.78, 1.18][year % 3];
            let base_wb = [[1.0, 1.0, 1.0], [1.08, 1.0, 0.88], [0.9, 1.0, 1.1]][year % 3];
            let shadow = rng.gen_bool(0.4).then(|| {
                let angle: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
                let (a, b) = (angle.cos(), angle.sin());
                let c = rng.gen_range(200.0..1400.0) * (a.abs() + b.abs());
                ([a, b, c], rng.gen_range(0.5..0.7))
            });
            Effects {
                gain: base_gain * rng.gen_range(0.92..1.08),
                white_balance: base_wb.map(|v: f32| v * rng.gen_range(0.97..1.03)),
                noise_sigma: 3.0,
                blur: 0,
                shadow,
                jpeg_quality: 88,
            }
        }
    }
}

/// The wall: procedural, or composed from `opts.source` (then `cracks` is the sources' own).
fn wall(
    opts: &Options,
    width: u32,
    height: u32,
    cracks: usize,
    years: usize,
) -> anyhow::Result<(Scene, Option<SourceUsed>)> {
    if opts.source.is_empty() {
        return Ok((
            Scene::generate(width, height, cracks, years, opts.seed),
            None,
        ));
    }
    let found = source::find(&opts.source, &opts.source_root)?;
    let photos = found
        .iter()
        .map(|(photo, mask)| source::load(photo, mask))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mut rng = StdRng::seed_from_u64(opts.seed);
    let composite = match opts.layout {
        Layout::Grid => source::compose(photos, width, height, &mut rng)?,
        Layout::Native => source::pack(photos, opts.width / 2)?,
    };
    let scene = Scene::of_composite(composite, years, opts.source_mm_per_px, rng, opts.seed);
    let used = scene.composite.as_ref().map(|c| SourceUsed {
        folders: opts
            .source
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
        photos_found: found.len(),
        photos_used: c.sources_used,
        scale: (c.scale * 1000.0).round() / 1000.0,
        cracks: scene.cracks.len(),
    });
    anyhow::ensure!(
        !scene.cracks.is_empty(),
        "the source photos' masks hold no crack of at least 40 pixels"
    );
    Ok((scene, used))
}

type Planned = (Scene, Option<SourceUsed>, Vec<Shot>, Vec<SurveyPlan>);

fn plan_uav(opts: &Options, rng: &mut StdRng) -> anyhow::Result<Planned> {
    if opts.layout == Layout::Native && !opts.source.is_empty() {
        return plan_passes(opts, rng);
    }
    anyhow::ensure!(
        opts.passes <= 1,
        "several passes need real photos laid as shot (--source with --layout native)"
    );
    let (w, h) = (opts.width, opts.height);
    let focal = 1.25 * f64::from(w);
    // 1.2 surface pixels (1.2 mm) per photo pixel, whatever the photo size.
    let distance = 1.2 * focal;
    let (fw, fh) = (
        f64::from(w) * distance / focal,
        f64::from(h) * distance / focal,
    );
    let (dx, dy) = (
        fw * (1.0 - opts.forward_overlap),
        fh * (1.0 - opts.side_overlap),
    );
    let n = opts.photos.max(1);
    let rows = ((n as f64 * dx / (1.5 * dy)).sqrt().round() as usize).clamp(1, n);
    let cols = n.div_ceil(rows);
    let margin = 300.0;
    let sw = ((cols - 1) as f64 * dx + fw + 2.0 * margin) as u32;
    let sh = ((rows - 1) as f64 * dy + fh + 2.0 * margin) as u32;
    let cracks = ((f64::from(sw) * f64::from(sh)) / 2.5e6).round().max(3.0) as usize;
    let (scene, used) = wall(opts, sw, sh, cracks, 1)?;
    let mut shots = Vec::with_capacity(n);
    'rows: for r in 0..rows {
        for c in 0..cols {
            if shots.len() == n {
                break 'rows;
            }
            let c = if r % 2 == 0 { c } else { cols - 1 - c };
            let target = (
                margin + fw / 2.0 + c as f64 * dx + rng.gen_range(-0.05..0.05) * dx,
                margin + fh / 2.0 + r as f64 * dy + rng.gen_range(-0.05..0.05) * dy,
            );
            let view = View {
                target,
                distance: distance * rng.gen_range(0.94..1.06),
                tilt: rng.gen_range(0.0..3f64.to_radians()),
                azimuth: rng.gen_range(0.0..std::f64::consts::TAU),
                roll: rng.gen_range(-3f64.to_radians()..3f64.to_radians()),
            };
            let camera = Camera::look_at(w, h, focal, view);
            let i = shots.len();
            shots.push(Shot {
                file_name: format!("uav_{:04}.jpg", i + 1),
                year: 0,
                camera,
                effects: effects(rng, Mode::Uav, 0),
                captured: format!(
                    "{YEAR0}:05:01 {:02}:{:02}:{:02}",
                    10 + i * 2 / 3600,
                    (i * 2 / 60) % 60,
                    (i * 2) % 60
                ),
            });
        }
    }
    let surveys = vec![SurveyPlan {
        name: "UAV flight".into(),
        captured_on: format!("{YEAR0}-05-01"),
        source: "uav".into(),
        photos: shots.iter().map(|s| s.file_name.clone()).collect(),
    }];
    Ok((scene, used, shots, surveys))
}

/// Centres of `n` footprints `f` wide that cover `[start, start + len]` evenly, overlapping
/// by at least `overlap` (one, centred, where the footprint covers it all).
fn line_of_shots(start: f64, len: f64, f: f64, overlap: f64) -> Vec<f64> {
    if len <= f {
        return vec![start + len / 2.0];
    }
    let n = ((len - f) / (f * (1.0 - overlap))).ceil() as usize + 1;
    let step = (len - f) / (n - 1) as f64;
    (0..n).map(|i| start + f / 2.0 + i as f64 * step).collect()
}

/// A pass takes no photo that shows less of the source photos than this (the rest is ground).
const MIN_SHOWN: f64 = 0.5;

/// The share of a photo's view that falls on a source photo (a 16×12 grid of samples).
fn shows_photo(scene: &Scene, camera: &Camera) -> f64 {
    let Some(composite) = &scene.composite else {
        return 1.0;
    };
    let to_surface = camera.photo_to_surface();
    let (w, h) = (f64::from(camera.width), f64::from(camera.height));
    let mut on = 0;
    for j in 0..12 {
        for i in 0..16 {
            let (x, y) = (
                (f64::from(i) + 0.5) * w / 16.0,
                (f64::from(j) + 0.5) * h / 12.0,
            );
            on += usize::from(
                apply(&to_surface, x, y).is_some_and(|(sx, sy)| composite.shows_photo(sx, sy)),
            );
        }
    }
    on as f64 / 192.0
}

/// UAV passes over real photos laid as shot: each pass a lawn-mower over every photo of the
/// wall, one photo pixel per source pixel in the first pass, 1.25x closer in the later ones;
/// views mostly over the ground (a photo's transparent parts, or past its edge) are not taken.
fn plan_passes(opts: &Options, rng: &mut StdRng) -> anyhow::Result<Planned> {
    let (w, h) = (opts.width, opts.height);
    let focal = 1.25 * f64::from(w);
    let passes = opts.passes.max(1);
    let (scene, used) = wall(opts, 0, 0, 0, passes)?;
    let pieces = scene
        .composite
        .as_ref()
        .map(|c| c.pieces.clone())
        .unwrap_or_default();
    let mut shots = Vec::new();
    let mut surveys = Vec::new();
    for pass in 0..passes {
        let (closer, max_roll): (f64, f64) = if pass == 0 { (1.0, 3.0) } else { (0.8, 8.0) };
        let distance = focal * closer;
        let (fw, fh) = (f64::from(w) * closer, f64::from(h) * closer);
        let year = YEAR0 + pass as i32;
        let mut names = Vec::new();
        for &[px, py, pw, ph] in &pieces {
            let xs = line_of_shots(f64::from(px), f64::from(pw), fw, opts.forward_overlap);
            let ys = line_of_shots(f64::from(py), f64::from(ph), fh, opts.side_overlap);
            let (jx, jy) = (0.05 * fw, 0.05 * fh);
            for (r, &y) in ys.iter().enumerate() {
                for k in 0..xs.len() {
                    let x = if r % 2 == 0 {
                        xs[k]
                    } else {
                        xs[xs.len() - 1 - k]
                    };
                    let view = View {
                        target: (x + rng.gen_range(-jx..jx), y + rng.gen_range(-jy..jy)),
                        distance: distance * rng.gen_range(0.94..1.06),
                        tilt: rng.gen_range(0.0..3f64.to_radians()),
                        azimuth: rng.gen_range(0.0..std::f64::consts::TAU),
                        roll: rng.gen_range(-max_roll.to_radians()..max_roll.to_radians()),
                    };
                    let camera = Camera::look_at(w, h, focal, view);
                    if shows_photo(&scene, &camera) < MIN_SHOWN {
                        continue;
                    }
                    let i = names.len();
                    let file_name = format!("pass{}_{:04}.jpg", pass + 1, i + 1);
                    names.push(file_name.clone());
                    shots.push(Shot {
                        file_name,
                        year: pass,
                        camera,
                        effects: effects(rng, Mode::Uav, pass),
                        captured: format!(
                            "{year}:05:01 {:02}:{:02}:{:02}",
                            10 + i * 2 / 3600,
                            (i * 2 / 60) % 60,
                            (i * 2) % 60
                        ),
                    });
                }
            }
        }
        surveys.push(SurveyPlan {
            name: format!("UAV pass {year}"),
            captured_on: format!("{year}-05-01"),
            source: "uav".into(),
            photos: names,
        });
    }
    Ok((scene, used, shots, surveys))
}

fn plan_manual(opts: &Options, rng: &mut StdRng) -> anyhow::Result<Planned> {
    anyhow::ensure!(
        opts.layout == Layout::Grid && opts.passes <= 1,
        "hand-held surveys take a grid wall and one pass each year (--layout grid, --passes 1)"
    );
    let (w, h) = (opts.width, opts.height);
    let focal = 1.25 * f64::from(w);
    let years = opts.years.max(1);
    let (scene, used) = wall(opts, 7200, 4800, 14, years)?;
    let n = opts.photos.max(1);
    let mut shots = Vec::with_capacity(n);
    let mut surveys: Vec<SurveyPlan> = (0..years)
        .map(|y| SurveyPlan {
            name: format!("Inspection {}", YEAR0 + y as i32),
            captured_on: format!("{}-06-1{}", YEAR0 + y as i32, y % 10),
            source: "manual".into(),
            photos: vec![],
        })
        .collect();
    for i in 0..n {
        let year = i * years / n;
        // Inspectors photograph defects: most views aim at a crack.
        let target = if rng.gen_bool(0.85) {
            let crack = &scene.cracks[rng.gen_range(0..scene.cracks.len())];
            let len = crack.length_by_year[year].min(crack.points.len());
            crack.points[rng.gen_range(0..len)]
        } else {
            (
                rng.gen_range(800.0..f64::from(scene.width) - 800.0),
                rng.gen_range(800.0..f64::from(scene.height) - 800.0),
            )
        };
        // Zoom up to 3x: 0.4 to 1.2 surface pixels per photo pixel.
        let footprint = rng.gen_range(0.4..1.2) * f64::from(w);
        let view = View {
            target,
            distance: footprint * focal / f64::from(w),
            tilt: rng.gen_range(0.0f64..1.0).sqrt() * 45f64.to_radians(),
            azimuth: rng.gen_range(0.0..std::f64::consts::TAU),
            roll: rng.gen_range(-15f64.to_radians()..15f64.to_radians()),
        };
        let camera = Camera::look_at(w, h, focal, view);
        let k = surveys[year].photos.len();
        let file_name = format!("y{}_{:04}.jpg", YEAR0 + year as i32, k + 1);
        surveys[year].photos.push(file_name.clone());
        shots.push(Shot {
            file_name,
            year,
            camera,
            effects: effects(rng, Mode::Manual, year),
            captured: format!(
                "{}:06:1{} 09:{:02}:{:02}",
                YEAR0 + year as i32,
                year % 10,
                (k / 60) % 60,
                k % 60
            ),
        });
    }
    Ok((scene, used, shots, surveys))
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
            for _ in 0..crate::config::cores().max(1) {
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
        categories: crate::coco::truth_categories(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::coco::Mask;

    fn small(mode: Mode, dir: &Path) -> Options {
        Options {
            mode,
            out: dir.to_path_buf(),
            photos: 6,
            seed: 7,
            width: 320,
            height: 240,
            forward_overlap: 0.7,
            side_overlap: 0.6,
            years: 2,
            min_overlap: 0.15,
            source: vec![],
            source_root: PathBuf::new(),
            source_mm_per_px: 1.0,
            layout: Layout::Grid,
            passes: 1,
        }
    }

    #[test]
    fn uav_survey_has_consistent_truth() {
        let dir = tempfile::tempdir().unwrap();
        let summary = run(&small(Mode::Uav, dir.path())).unwrap();
        assert_eq!(summary.photos, 6);
        let truth: CocoFile =
            serde_json::from_slice(&std::fs::read(dir.path().join("truth.json")).unwrap()).unwrap();
        assert_eq!(truth.images.len(), 6);
        for img in &truth.images {
            let photo = image::open(dir.path().join("photos").join(&img.file_name)).unwrap();
            assert_eq!((photo.width(), photo.height()), (320, 240));
        }
        // Every annotation's mask decodes at its image's size, and its bbox agrees.
        for a in &truth.annotations {
            let img = &truth.images[(a.image_id - 1) as usize];
            let m = Mask::from_segmentation(&a.segmentation, img.width, img.height).unwrap();
            let b = m.bbox().unwrap();
            assert_eq!(
                a.bbox.unwrap(),
                [b[0] as f64, b[1] as f64, b[2] as f64, b[3] as f64]
            );
        }
        // 70 % forward overlap: neighbours along a flight line overlap.
        let overlaps: OverlapTruth =
            serde_json::from_slice(&std::fs::read(dir.path().join("overlaps.json")).unwrap())
                .unwrap();
        assert!(overlaps
            .pairs
            .iter()
            .any(|p| p.a == "uav_0001.jpg" && p.b == "uav_0002.jpg" && p.overlap > 0.5));
        // The same seed gives the same survey.
        let again = tempfile::tempdir().unwrap();
        assert_eq!(run(&small(Mode::Uav, again.path())).unwrap(), summary);
        assert_eq!(
            std::fs::read(dir.path().join("truth.json")).unwrap(),
            std::fs::read(again.path().join("truth.json")).unwrap()
        );
    }

    #[test]
    fn manual_survey_spans_years() {
        let dir = tempfile::tempdir().unwrap();
        let summary = run(&small(Mode::Manual, dir.path())).unwrap();
        assert_eq!(summary.photos, 6);
        let plan: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("surveys.json")).unwrap())
                .unwrap();
        assert_eq!(plan["surveys"].as_array().unwrap().len(), 2);
        assert_eq!(plan["surveys"][1]["captured_on"], "2025-06-11");
    }

    /// How much darker the photo is under its crack annotations than elsewhere (grey levels).
    fn crack_contrast(dir: &Path) -> Vec<f64> {
        let truth: CocoFile =
            serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
        let mut out = Vec::new();
        for img in &truth.images {
            let photo = image::open(dir.join("photos").join(&img.file_name))
                .unwrap()
                .to_luma8();
            let mean_all = photo.pixels().map(|p| f64::from(p[0])).sum::<f64>()
                / f64::from(img.width * img.height);
            for a in truth
                .annotations
                .iter()
                .filter(|a| a.image_id == img.id && a.category_id == CRACK)
            {
                let m = Mask::from_segmentation(&a.segmentation, img.width, img.height).unwrap();
                let (mut sum, mut n) = (0.0, 0.0);
                for (i, &v) in m.data.iter().enumerate() {
                    if v != 0 {
                        sum += f64::from(photo.as_raw()[i]);
                        n += 1.0;
                    }
                }
                out.push(mean_all - sum / n);
            }
        }
        out
    }

    /// `n` source photos `w`×`h`: grey concrete with one dark crack each, its mask beside it.
    fn source_photos(n: u32, w: u32, h: u32) -> tempfile::TempDir {
        let src = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(src.path().join("img")).unwrap();
        std::fs::create_dir_all(src.path().join("masks")).unwrap();
        for k in 0..n {
            let row = 20 + (7 * k) % (h - 40);
            let photo = image::RgbImage::from_fn(w, h, |x, y| {
                let v = 150 + ((x * 7 + y * 13 + k) % 23) as u8;
                if y.abs_diff(row) <= 1 && (20..w - 20).contains(&x) {
                    image::Rgb([40, 40, 40])
                } else {
                    image::Rgb([v, v, v])
                }
            });
            let mask = image::GrayImage::from_fn(w, h, |x, y| {
                image::Luma([if y.abs_diff(row) <= 1 && (20..w - 20).contains(&x) {
                    255
                } else {
                    0
                }])
            });
            photo
                .save(src.path().join(format!("img/s{k}.png")))
                .unwrap();
            mask.save(src.path().join(format!("masks/s{k}.png")))
                .unwrap();
        }
        src
    }

    #[test]
    fn a_wall_from_source_photos_keeps_their_cracks() {
        let src = source_photos(12, 160, 120);
        let dir = tempfile::tempdir().unwrap();
        let mut opts = small(Mode::Uav, dir.path());
        opts.source = vec![src.path().to_path_buf()];
        let summary = run(&opts).unwrap();
        assert!(
            summary.annotations > 0 && summary.defect_pairs > 0,
            "{summary:?}"
        );
        let plan: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("surveys.json")).unwrap())
                .unwrap();
        assert_eq!(plan["source"]["photos_found"], 12);
        // Every crack annotation lies on dark crack pixels of its photo.
        let contrast = crack_contrast(dir.path());
        assert!(!contrast.is_empty());
        assert!(
            contrast.iter().all(|&c| c > 40.0),
            "crack masks off the cracks: {contrast:?}"
        );
    }

    #[test]
    fn passes_over_photos_laid_as_shot_link_their_cracks_across_years() {
        let src = source_photos(2, 500, 400);
        let dir = tempfile::tempdir().unwrap();
        let mut opts = small(Mode::Uav, dir.path());
        opts.source = vec![src.path().to_path_buf()];
        opts.layout = Layout::Native;
        opts.passes = 2;
        let summary = run(&opts).unwrap();
        let plan: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("surveys.json")).unwrap())
                .unwrap();
        // Nothing resized: the wall keeps the sources' own scale.
        assert_eq!(plan["source"]["scale"], 1.0);
        assert_eq!(plan["mm_per_px"], 1.0);
        let surveys = plan["surveys"].as_array().unwrap();
        assert_eq!(surveys.len(), 2);
        assert_eq!(surveys[0]["captured_on"], "2024-05-01");
        assert_eq!(surveys[1]["captured_on"], "2025-05-01");
        // A 500×400 photo under a 320×240 footprint: 3×3 shots at 0.7 / 0.6 overlap in pass 1;
        // 1.25x closer (256×192) in pass 2: 5×4.
        let counts: Vec<usize> = surveys
            .iter()
            .map(|s| s["photos"].as_array().unwrap().len())
            .collect();
        assert_eq!(counts, [2 * 9, 2 * 20], "{summary:?}");
        let truth: CocoFile =
            serde_json::from_slice(&std::fs::read(dir.path().join("truth.json")).unwrap()).unwrap();
        let pass_of = |image_id: i64| {
            let name = &truth.images[image_id as usize - 1].file_name;
            name.split('_').next().unwrap().to_string()
        };
        let by_id: HashMap<i64, &CocoAnnotation> =
            truth.annotations.iter().map(|a| (a.id, a)).collect();
        // The same crack links photos of the two passes: defect pairs across the years.
        let across = truth
            .defect_pairs
            .as_ref()
            .unwrap()
            .iter()
            .filter(|(a, b)| pass_of(by_id[a].image_id) != pass_of(by_id[b].image_id))
            .count();
        assert!(across > 0, "no defect pair across the passes: {summary:?}");
        let cracks: BTreeSet<i64> = truth
            .annotations
            .iter()
            .filter(|a| a.category_id == CRACK)
            .filter_map(|a| a.defect_id)
            .collect();
        assert_eq!(cracks.len(), 2, "one crack per source photo");
        // Every crack annotation lies on dark crack pixels of its photo.
        let contrast = crack_contrast(dir.path());
        assert!(contrast.iter().all(|&c| c > 40.0), "{contrast:?}");
        // A grid wall cannot take passes, nor a hand-held survey a native wall.
        opts.layout = Layout::Grid;
        assert!(run(&opts).is_err());
        opts.layout = Layout::Native;
        opts.passes = 1;
        opts.mode = Mode::Manual;
        assert!(run(&opts).is_err());
    }

    #[test]
    fn a_wall_from_uav75_keeps_its_cracks() {
        let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/uav75");
        if !data.exists() {
            eprintln!("skipping: {} is absent", data.display());
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let mut opts = small(Mode::Manual, dir.path());
        opts.source = vec![data];
        opts.width = 640;
        opts.height = 480;
        let summary = run(&opts).unwrap();
        assert!(summary.annotations > 0, "{summary:?}");
        // Real cracks are thin and their labels line-wise: most masks sit on darker pixels.
        let contrast = crack_contrast(dir.path());
        let darker = contrast.iter().filter(|&&c| c > 5.0).count();
        assert!(
            darker * 10 >= contrast.len() * 8,
            "crack masks off the cracks: {contrast:?}"
        );
    }
}

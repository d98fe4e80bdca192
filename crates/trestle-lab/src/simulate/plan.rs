//! Where the photos are taken from: the wall of a survey, and the shots of a UAV's lawn-mower
//! pattern, of yearly passes over real photos laid out whole, or of an inspector's oblique
//! hand-held views, with each year's photo effects.

use super::*;

pub(crate) struct Shot {
    pub(crate) file_name: String,
    pub(crate) year: usize,
    pub(crate) camera: Camera,
    pub(crate) effects: Effects,
    pub(crate) captured: String,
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

pub(crate) fn effects(rng: &mut StdRng, mode: Mode, year: usize) -> Effects {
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
pub(crate) fn wall(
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

pub(crate) type Planned = (Scene, Option<SourceUsed>, Vec<Shot>, Vec<SurveyPlan>);

pub(crate) fn plan_uav(opts: &Options, rng: &mut StdRng) -> anyhow::Result<Planned> {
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
pub(crate) fn line_of_shots(start: f64, len: f64, f: f64, overlap: f64) -> Vec<f64> {
    if len <= f {
        return vec![start + len / 2.0];
    }
    let n = ((len - f) / (f * (1.0 - overlap))).ceil() as usize + 1;
    let step = (len - f) / (n - 1) as f64;
    (0..n).map(|i| start + f / 2.0 + i as f64 * step).collect()
}

/// A pass takes no photo that shows less of the source photos than this (the rest is ground).
pub(crate) const MIN_SHOWN: f64 = 0.5;

/// The share of a photo's view that falls on a source photo (a 16×12 grid of samples).
pub(crate) fn shows_photo(scene: &Scene, camera: &Camera) -> f64 {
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
pub(crate) fn plan_passes(opts: &Options, rng: &mut StdRng) -> anyhow::Result<Planned> {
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

pub(crate) fn plan_manual(opts: &Options, rng: &mut StdRng) -> anyhow::Result<Planned> {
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

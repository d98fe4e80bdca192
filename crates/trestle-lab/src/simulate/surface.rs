//! A procedural planar surface: concrete texture, formwork joints, cracks (with growth over
//! the years) and rulers, in surface pixels at a known mm per pixel.

use image::{Rgb, RgbImage};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::source::{self, Composite};

pub struct Crack {
    pub defect_id: i64,
    /// The full-grown path, surface pixels.
    pub points: Vec<(f64, f64)>,
    pub width: f64,
    /// How many points of the path exist in each year (cracks grow).
    pub length_by_year: Vec<usize>,
    /// A crack of a real photo: its id in the composite's label map. Its `points` are then its
    /// visibility cells, not a path, and it does not grow.
    pub label: Option<u16>,
}

pub struct Ruler {
    /// Corners, surface pixels, clockwise.
    pub corners: [(f64, f64); 4],
}

pub struct Scene {
    pub width: u32,
    pub height: u32,
    pub mm_per_px: f64,
    pub cracks: Vec<Crack>,
    pub rulers: Vec<Ruler>,
    pub joint_spacing: u32,
    pub seed: u64,
    /// A wall composed from real photos (`--source`) instead of the procedural texture.
    pub composite: Option<Composite>,
}

fn hash(x: i64, y: i64, seed: u64) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ seed;
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

fn value_noise(x: f32, y: f32, scale: f32, seed: u64) -> f32 {
    let (fx, fy) = (x / scale, y / scale);
    let (ix, iy) = (fx.floor(), fy.floor());
    let (tx, ty) = (fx - ix, fy - iy);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (ix, iy) = (ix as i64, iy as i64);
    let a = hash(ix, iy, seed);
    let b = hash(ix + 1, iy, seed);
    let c = hash(ix, iy + 1, seed);
    let d = hash(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

impl Scene {
    /// Random cracks and rulers on a `width`×`height` wall.
    pub fn generate(width: u32, height: u32, cracks: usize, years: usize, seed: u64) -> Self {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut list = Vec::with_capacity(cracks);
        let margin = 150.0;
        for n in 0..cracks {
            let mut p = (
                rng.gen_range(margin..f64::from(width) - margin),
                rng.gen_range(margin..f64::from(height) - margin),
            );
            let mut heading: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
            let steps = rng.gen_range(60..220);
            let mut points = vec![p];
            for _ in 0..steps {
                heading += rng.gen_range(-0.35..0.35);
                p = (p.0 + 6.0 * heading.cos(), p.1 + 6.0 * heading.sin());
                if p.0 < margin / 2.0
                    || p.1 < margin / 2.0
                    || p.0 > f64::from(width) - margin / 2.0
                    || p.1 > f64::from(height) - margin / 2.0
                {
                    break;
                }
                points.push(p);
            }
            let full = points.len();
            let grows = years > 1 && rng.gen_bool(0.5);
            let length_by_year = (0..years)
                .map(|y| {
                    if grows {
                        let frac = 0.7 + 0.3 * (y as f64 / (years - 1) as f64);
                        ((full as f64 * frac) as usize).max(2)
                    } else {
                        full
                    }
                })
                .collect();
            list.push(Crack {
                defect_id: n as i64 + 1,
                points,
                width: rng.gen_range(1.5..4.0),
                length_by_year,
                label: None,
            });
        }
        let rulers = place_rulers(&list, &mut rng);
        Self {
            width,
            height,
            mm_per_px: 1.0,
            cracks: list,
            rulers,
            joint_spacing: 900,
            seed,
            composite: None,
        }
    }

    /// The wall of real photos and their crack masks composed by [`source::compose`] (with
    /// `rng`, then seeded by `seed`) or [`source::pack`]: its cracks, and rulers laid beside
    /// some of them; at `source_mm_per_px` divided by the scale the sources were resized by.
    pub fn of_composite(
        mut composite: Composite,
        years: usize,
        source_mm_per_px: f64,
        mut rng: StdRng,
        seed: u64,
    ) -> Self {
        let (width, height) = composite.image.dimensions();
        let cells = source::crack_cells(&composite.labels, width);
        let mut cracks: Vec<Crack> = cells
            .into_iter()
            .enumerate()
            .filter(|(_, c)| !c.is_empty())
            .map(|(k, points)| Crack {
                defect_id: k as i64 + 1,
                length_by_year: vec![points.len(); years.max(1)],
                points,
                width: 0.0,
                label: Some(k as u16 + 1),
            })
            .collect();
        let rulers = place_rulers(&cracks, &mut rng);
        // A ruler hides what lies under it.
        for ruler in &rulers {
            for_each_in_ruler(ruler, width, height, |x, y| {
                composite.labels[y as usize * width as usize + x as usize] = 0;
            });
        }
        let cells = source::crack_cells(&composite.labels, width);
        cracks.retain_mut(|c| {
            let k = usize::from(c.label.unwrap_or(0)).wrapping_sub(1);
            match cells.get(k) {
                Some(points) if !points.is_empty() => {
                    c.length_by_year = vec![points.len(); years.max(1)];
                    c.points = points.clone();
                    true
                }
                _ => false,
            }
        });
        Self {
            width,
            height,
            mm_per_px: source_mm_per_px / composite.scale,
            cracks,
            rulers,
            joint_spacing: 0,
            seed,
            composite: Some(composite),
        }
    }
}

/// The same ruler, laid beside several different cracks.
fn place_rulers(list: &[Crack], rng: &mut StdRng) -> Vec<Ruler> {
    {
        let mut rulers = Vec::new();
        for crack in list.iter().step_by(3).take(6) {
            let (x, y) = crack.points[crack.points.len() / 2];
            let angle: f64 = rng.gen_range(-0.3..0.3);
            let (dx, dy) = (angle.cos(), angle.sin());
            let (ox, oy) = (x + 60.0 * -dy, y + 60.0 * dx);
            let (len, thick) = (400.0, 44.0);
            let corners = [
                (ox, oy),
                (ox + len * dx, oy + len * dy),
                (ox + len * dx - thick * dy, oy + len * dy + thick * dx),
                (ox - thick * dy, oy + thick * dx),
            ];
            rulers.push(Ruler { corners });
        }
        rulers
    }
}

impl Scene {
    /// The wall as it looked in `year`: texture, joints, rulers and that year's cracks.
    pub fn render(&self, year: usize) -> RgbImage {
        if let Some(composite) = &self.composite {
            let mut img = composite.image.clone();
            for ruler in &self.rulers {
                draw_ruler(&mut img, ruler);
            }
            return img;
        }
        let (w, h) = (self.width, self.height);
        let mut img = RgbImage::new(w, h);
        let seed = self.seed;
        let rows_per_chunk = 64usize;
        let stride = w as usize * 3;
        let threads = trestle_core::machine::cores().max(1);
        let chunks: Vec<(usize, &mut [u8])> = img
            .chunks_mut(stride * rows_per_chunk)
            .enumerate()
            .collect();
        let per_thread = chunks.len().div_ceil(threads);
        let mut groups: Vec<Vec<(usize, &mut [u8])>> = Vec::new();
        let mut it = chunks.into_iter().peekable();
        while it.peek().is_some() {
            groups.push(it.by_ref().take(per_thread).collect());
        }
        std::thread::scope(|s| {
            for group in groups {
                s.spawn(move || {
                    for (chunk_index, chunk) in group {
                        for (row, line) in chunk.chunks_mut(stride).enumerate() {
                            let y = (chunk_index * rows_per_chunk + row) as f32;
                            for x in 0..w as usize {
                                let xf = x as f32;
                                let n = 0.45 * value_noise(xf, y, 311.0, seed)
                                    + 0.25 * value_noise(xf, y, 67.0, seed ^ 1)
                                    + 0.17 * value_noise(xf, y, 13.0, seed ^ 2)
                                    + 0.13 * value_noise(xf, y, 3.0, seed ^ 3);
                                let pore = hash(x as i64 / 2, y as i64 / 2, seed ^ 4);
                                let mut v = 95.0 + 110.0 * n;
                                if pore > 0.985 {
                                    v *= 0.55;
                                } else if pore < 0.01 {
                                    v = (v * 1.25).min(255.0);
                                }
                                let px = &mut line[x * 3..x * 3 + 3];
                                px[0] = (v * 1.02).min(255.0) as u8;
                                px[1] = v as u8;
                                px[2] = (v * 0.95) as u8;
                            }
                        }
                    }
                });
            }
        });
        self.draw_joints(&mut img);
        for ruler in &self.rulers {
            draw_ruler(&mut img, ruler);
        }
        for crack in &self.cracks {
            let n = crack
                .length_by_year
                .get(year)
                .copied()
                .unwrap_or(crack.points.len());
            draw_polyline(
                &mut img,
                &crack.points[..n.min(crack.points.len())],
                crack.width,
                0.32,
            );
        }
        img
    }

    fn draw_joints(&self, img: &mut RgbImage) {
        let (w, h) = img.dimensions();
        let s = self.joint_spacing;
        for x in (s..w).step_by(s as usize) {
            let line: Vec<(f64, f64)> = (0..h)
                .step_by(8)
                .map(|y| {
                    (
                        f64::from(x) + 2.0 * (f64::from(y) / 97.0).sin(),
                        f64::from(y),
                    )
                })
                .collect();
            draw_polyline(img, &line, 5.0, 0.55);
        }
        for y in (2 * s..h).step_by(2 * s as usize) {
            let line: Vec<(f64, f64)> = (0..w)
                .step_by(8)
                .map(|x| {
                    (
                        f64::from(x),
                        f64::from(y) + 2.0 * (f64::from(x) / 131.0).sin(),
                    )
                })
                .collect();
            draw_polyline(img, &line, 4.0, 0.6);
        }
    }
}

/// Darkens a band of `width` px along the path (anti-aliased edges).
pub fn draw_polyline(img: &mut RgbImage, points: &[(f64, f64)], width: f64, darkness: f32) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let half = width / 2.0;
    for seg in points.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        let x0 = (a.0.min(b.0) - half - 2.0).floor().max(0.0) as i64;
        let x1 = (a.0.max(b.0) + half + 2.0).ceil().min((w - 1) as f64) as i64;
        let y0 = (a.1.min(b.1) - half - 2.0).floor().max(0.0) as i64;
        let y1 = (a.1.max(b.1) + half + 2.0).ceil().min((h - 1) as f64) as i64;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d = segment_distance((x as f64 + 0.5, y as f64 + 0.5), a, b);
                let cover = (half + 0.5 - d).clamp(0.0, 1.0) as f32;
                if cover <= 0.0 {
                    continue;
                }
                let px = img.get_pixel_mut(x as u32, y as u32);
                let factor = 1.0 - cover * (1.0 - darkness);
                // Darkest wins where segments overlap.
                for c in px.0.iter_mut() {
                    let target = (f32::from(*c) * factor) as u8;
                    *c = (*c).min(target.max(1));
                }
            }
        }
    }
}

pub fn segment_distance(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (vx, vy) = (b.0 - a.0, b.1 - a.1);
    let len2 = vx * vx + vy * vy;
    let t = if len2 == 0.0 {
        0.0
    } else {
        (((p.0 - a.0) * vx + (p.1 - a.1) * vy) / len2).clamp(0.0, 1.0)
    };
    let (cx, cy) = (a.0 + t * vx, a.1 + t * vy);
    ((p.0 - cx).powi(2) + (p.1 - cy).powi(2)).sqrt()
}

const DIGITS: [[u8; 5]; 10] = [
    [7, 5, 5, 5, 7],
    [2, 6, 2, 2, 7],
    [7, 1, 7, 4, 7],
    [7, 1, 7, 1, 7],
    [5, 5, 7, 1, 1],
    [7, 4, 7, 1, 7],
    [7, 4, 7, 5, 7],
    [7, 1, 2, 2, 2],
    [7, 5, 7, 5, 7],
    [7, 5, 7, 1, 7],
];

/// Calls `f(x, y, s, t)` for every wall pixel inside the ruler, `s` along it and `t` across.
fn for_each_ruler_pixel(ruler: &Ruler, w: u32, h: u32, mut f: impl FnMut(u32, u32, f64, f64)) {
    let [o, a, _, d] = ruler.corners;
    let (ux, uy) = ((a.0 - o.0), (a.1 - o.1));
    let len = (ux * ux + uy * uy).sqrt();
    let (ux, uy) = (ux / len, uy / len);
    let (vx, vy) = ((d.0 - o.0), (d.1 - o.1));
    let thick = (vx * vx + vy * vy).sqrt();
    let (vx, vy) = (vx / thick, vy / thick);
    let xs = ruler.corners.iter().map(|c| c.0);
    let ys = ruler.corners.iter().map(|c| c.1);
    let x0 = xs.clone().fold(f64::MAX, f64::min).max(0.0) as u32;
    let x1 = (xs.fold(f64::MIN, f64::max).max(0.0) as u32).min(w - 1);
    let y0 = ys.clone().fold(f64::MAX, f64::min).max(0.0) as u32;
    let y1 = (ys.fold(f64::MIN, f64::max).max(0.0) as u32).min(h - 1);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let (px, py) = (f64::from(x) + 0.5 - o.0, f64::from(y) + 0.5 - o.1);
            let (s, t) = (px * ux + py * uy, px * vx + py * vy);
            if s < 0.0 || s > len || t < 0.0 || t > thick {
                continue;
            }
            f(x, y, s, t);
        }
    }
}

fn for_each_in_ruler(ruler: &Ruler, w: u32, h: u32, mut f: impl FnMut(u32, u32)) {
    for_each_ruler_pixel(ruler, w, h, |x, y, _, _| f(x, y));
}

/// A yellow ruler with tick marks every 10 px and numbers every 100 px.
fn draw_ruler(img: &mut RgbImage, ruler: &Ruler) {
    let (w, h) = img.dimensions();
    for_each_ruler_pixel(ruler, w, h, |x, y, s, t| {
        let mut color = Rgb([235, 200, 40]);
        let tick_len = if (s as i64) % 100 < 2 {
            22.0
        } else if (s as i64) % 50 < 2 {
            16.0
        } else {
            10.0
        };
        if (s as i64) % 10 < 2 && t < tick_len {
            color = Rgb([20, 20, 20]);
        }
        // The centimetre number, in a 3×5 font scaled by 4, below the long ticks.
        let cm = (s / 100.0).floor() as usize;
        let (gx, gy) = (s - cm as f64 * 100.0 - 6.0, t - 24.0);
        if (0.0..12.0).contains(&gx) && (0.0..20.0).contains(&gy) {
            let bits = DIGITS[cm % 10][(gy / 4.0) as usize];
            if bits & (4 >> ((gx / 4.0) as u8)) != 0 {
                color = Rgb([20, 20, 20]);
            }
        }
        img.put_pixel(x, y, color);
    });
}

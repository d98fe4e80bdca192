//! A wall composed from real photos with crack masks (`trestle-lab simulate --source`): the photos
//! are laid out in a grid, each resized to cover its cell, with linearly blended seams; their
//! crack masks become crack instances (connected components, gaps of up to 2 px bridged), each
//! one physical defect of the wall. Or ([`pack`]) the photos are laid side by side at their own
//! scale, uncropped, on a plain ground: drone passes over real photos as they were shot.
//!
//! A source folder is searched recursively for photos that have a mask twin: a file of the same
//! stem in a sibling folder whose name contains `mask` or `lab` (uav75's `train_img`/`train_lab`,
//! CrackForest's `image`/`masks_png_derived`, uavcrack's `images`/`masks`). A mask pixel is
//! crack where its red channel is at least 250 (uav75 marks planking 204: not a crack).

use std::path::{Path, PathBuf};

use anyhow::Context;
use image::{imageops::FilterType, GrayImage, RgbImage};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;

/// A source photo and its crack mask (255 = crack), the same size.
pub struct SourcePhoto {
    pub name: String,
    pub image: RgbImage,
    pub cracks: GrayImage,
    /// Where the photo has pixels (255), for a photo with transparent parts (a mosaic of
    /// tiles, say); `None`: all of it.
    pub covered: Option<GrayImage>,
}

/// Cracks smaller than this (composed surface pixels) are dropped: not a defect anyone reports.
const MIN_CRACK_PIXELS: usize = 40;
/// Visibility cells: two photos share a part of a crack when they both see 3 of its cells.
pub const CELL: u32 = 6;

fn is_photo(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref(),
        Some("jpg" | "jpeg" | "png" | "bmp" | "tif" | "tiff")
    )
}

fn mask_twin(photo: &Path) -> Option<PathBuf> {
    let folder = photo.parent()?;
    let parent = folder.parent()?;
    let stem = photo.file_stem()?.to_str()?;
    let mut siblings: Vec<PathBuf> = std::fs::read_dir(parent)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir() && p != folder)
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.contains("mask") || n.contains("lab"))
        })
        .collect();
    siblings.sort();
    siblings.iter().find_map(|dir| {
        ["png", "PNG", "bmp", "jpg"]
            .iter()
            .map(|ext| dir.join(format!("{stem}.{ext}")))
            .find(|p| p.is_file())
    })
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk(&p, out)?;
        } else if is_photo(&p) {
            out.push(p);
        }
    }
    Ok(())
}

/// One set of a list of labelled photos, as `models/training/list_files.py` and the export's
/// `test_files` write it, and as `bench-detection` and [`find`] read it.
#[derive(Debug, serde::Deserialize)]
pub struct ListedSet {
    /// Which label pixels are crack: `red==255` (uav75) or `luma>=128`.
    pub crack: String,
    /// `[image, label]`, relative to the data root.
    pub pairs: Vec<[String; 2]>,
}

/// The photos of a list of labelled photos ([`ListedSet`] per set), relative to `root`.
fn listed(file: &Path, root: &Path) -> anyhow::Result<Vec<(PathBuf, PathBuf)>> {
    let sets: std::collections::BTreeMap<String, ListedSet> = serde_json::from_slice(
        &std::fs::read(file).with_context(|| format!("reading {}", file.display()))?,
    )
    .with_context(|| format!("{}: not a list of labelled photos", file.display()))?;
    let mut pairs = Vec::new();
    for [photo, mask] in sets.into_values().flat_map(|s| s.pairs) {
        let (photo, mask) = (root.join(photo), root.join(mask));
        anyhow::ensure!(photo.is_file(), "{}: listed but missing", photo.display());
        anyhow::ensure!(mask.is_file(), "{}: listed but missing", mask.display());
        pairs.push((photo, mask));
    }
    Ok(pairs)
}

/// Every photo with a mask twin under `dirs`, in path order (mask folders are not photos). An
/// entry that is a `.json` file lists the photos instead ([`listed`]), relative to `root`.
pub fn find(dirs: &[PathBuf], root: &Path) -> anyhow::Result<Vec<(PathBuf, PathBuf)>> {
    let mut pairs = Vec::new();
    for dir in dirs {
        if dir.is_file() && dir.extension().is_some_and(|e| e == "json") {
            pairs.extend(listed(dir, root)?);
            continue;
        }
        let mut files = Vec::new();
        walk(dir, &mut files).with_context(|| format!("reading {}", dir.display()))?;
        for photo in files {
            let in_mask_folder = photo
                .parent()
                .and_then(|p| p.file_name())
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.contains("mask") || n.contains("lab"));
            if in_mask_folder {
                continue;
            }
            if let Some(mask) = mask_twin(&photo) {
                pairs.push((photo, mask));
            }
        }
    }
    if pairs.is_empty() {
        anyhow::bail!(
            "no photo with a crack mask under {:?} (a mask is a file of the same stem in a sibling folder named *mask* or *lab*)",
            dirs
        );
    }
    Ok(pairs)
}

pub fn load(photo: &Path, mask: &Path) -> anyhow::Result<SourcePhoto> {
    let decoded = image::open(photo).with_context(|| format!("decoding {}", photo.display()))?;
    let covered = decoded.color().has_alpha().then(|| {
        let rgba = decoded.to_rgba8();
        GrayImage::from_fn(rgba.width(), rgba.height(), |x, y| {
            image::Luma([if rgba.get_pixel(x, y)[3] >= 128 {
                255
            } else {
                0
            }])
        })
    });
    let image = decoded.to_rgb8();
    let raw = image::open(mask)
        .with_context(|| format!("decoding {}", mask.display()))?
        .to_rgb8();
    if raw.dimensions() != image.dimensions() {
        anyhow::bail!(
            "{} is {:?} but its mask is {:?}",
            photo.display(),
            image.dimensions(),
            raw.dimensions()
        );
    }
    let cracks = GrayImage::from_fn(raw.width(), raw.height(), |x, y| {
        image::Luma([if raw.get_pixel(x, y)[0] >= 250 {
            255
        } else {
            0
        }])
    });
    Ok(SourcePhoto {
        name: photo.display().to_string(),
        image,
        cracks,
        covered,
    })
}

/// The composed wall: its picture and, per pixel, the crack it shows (0: none).
pub struct Composite {
    pub image: RgbImage,
    pub labels: Vec<u16>,
    /// How much the sources were enlarged (below 1: reduced) to fill the wall.
    pub scale: f64,
    pub sources_used: usize,
    /// Where each source photo lies on the wall (packed walls only): `[x, y, width, height]`.
    pub pieces: Vec<[u32; 4]>,
    /// Packed walls: which pixels show a photo (not the plain ground). Empty: every pixel.
    pub covered: Vec<bool>,
}

impl Composite {
    pub fn label(&self, x: u32, y: u32) -> u16 {
        self.labels[(y as usize) * self.image.width() as usize + x as usize]
    }

    /// Whether the wall pixel shows a photo (false off the wall and on a packed wall's ground).
    pub fn shows_photo(&self, x: f64, y: f64) -> bool {
        let (w, h) = self.image.dimensions();
        if !(x >= 0.0 && y >= 0.0 && x < f64::from(w) && y < f64::from(h)) {
            return false;
        }
        self.covered.is_empty() || self.covered[y as usize * w as usize + x as usize]
    }
}

/// Lays `sources` (shuffled by `rng`) over a `width`×`height` wall, each used at most once.
pub fn compose(
    mut sources: Vec<SourcePhoto>,
    width: u32,
    height: u32,
    rng: &mut StdRng,
) -> anyhow::Result<Composite> {
    anyhow::ensure!(!sources.is_empty(), "no source photos");
    sources.shuffle(rng);
    let (w, h) = (f64::from(width), f64::from(height));
    // The largest pitch whose grid needs no more cells than there are sources.
    let mut pitch = (w * h / sources.len() as f64).sqrt().max(16.0);
    let cells = |p: f64| ((w / p).ceil() as usize, (h / p).ceil() as usize);
    while {
        let (c, r) = cells(pitch);
        c * r > sources.len()
    } {
        pitch *= 1.01;
    }
    let (cols, rows) = cells(pitch);
    let pitch = pitch.ceil() as u32;
    let seam = (pitch / 12).max(2);
    let side = pitch + seam;
    let mean_short = sources
        .iter()
        .map(|s| f64::from(s.image.width().min(s.image.height())))
        .sum::<f64>()
        / sources.len() as f64;
    let used = cols * rows;

    let n = width as usize * height as usize;
    let mut acc = vec![0f32; n * 3];
    let mut weight = vec![0f32; n];
    let mut crack = vec![false; n];
    // A weight that ramps over the seam on inner edges; the cells' ramps sum to one.
    let ramp = |t: u32, inner_before: bool, inner_after: bool| -> f32 {
        let mut v = 1.0f32;
        if inner_before && t < seam {
            v = v.min((t as f32 + 0.5) / seam as f32);
        }
        if inner_after && t >= pitch {
            v = v.min(1.0 - (t - pitch) as f32 / seam as f32 - 0.5 / seam as f32);
        }
        v.max(0.0)
    };
    for (k, src) in sources.iter().take(used).enumerate() {
        let (ci, cj) = ((k % cols) as u32, (k / cols) as u32);
        // Cover the cell, then crop its centre.
        let (sw, sh) = src.image.dimensions();
        let s = f64::from(side) / f64::from(sw.min(sh));
        let (rw, rh) = (
            ((f64::from(sw) * s).round() as u32).max(side),
            ((f64::from(sh) * s).round() as u32).max(side),
        );
        let img = image::imageops::resize(&src.image, rw, rh, FilterType::Triangle);
        let mask = image::imageops::resize(&src.cracks, rw, rh, FilterType::Triangle);
        let (ox, oy) = ((rw - side) / 2, (rh - side) / 2);
        let (x0, y0) = (ci * pitch, cj * pitch);
        for ty in 0..side {
            let y = y0 + ty;
            if y >= height {
                break;
            }
            let wy = ramp(ty, cj > 0, cj + 1 < rows as u32);
            for tx in 0..side {
                let x = x0 + tx;
                if x >= width {
                    break;
                }
                let wgt = wy * ramp(tx, ci > 0, ci + 1 < cols as u32);
                if wgt <= 0.0 {
                    continue;
                }
                let i = y as usize * width as usize + x as usize;
                let p = img.get_pixel(ox + tx, oy + ty);
                for c in 0..3 {
                    acc[i * 3 + c] += wgt * f32::from(p[c]);
                }
                weight[i] += wgt;
                // The cell whose weight is largest owns the pixel's crack label.
                let owner = tx >= seam / 2 || ci == 0;
                let owner = owner && (ty >= seam / 2 || cj == 0);
                let owner = owner
                    && (tx < pitch + seam / 2 || ci + 1 == cols as u32)
                    && (ty < pitch + seam / 2 || cj + 1 == rows as u32);
                if owner && mask.get_pixel(ox + tx, oy + ty)[0] >= 64 {
                    crack[i] = true;
                }
            }
        }
    }
    let mut image = RgbImage::new(width, height);
    for (i, px) in image.pixels_mut().enumerate() {
        let wgt = weight[i].max(1e-6);
        for c in 0..3 {
            px[c] = (acc[i * 3 + c] / wgt).round().clamp(0.0, 255.0) as u8;
        }
    }
    drop(acc);
    let labels = components(&crack, width, height)?;
    Ok(Composite {
        image,
        labels,
        scale: f64::from(side) / mean_short,
        sources_used: used,
        pieces: Vec::new(),
        covered: Vec::new(),
    })
}

/// Lays `sources` side by side at their own scale, uncropped, in shelves (tallest first), `gap`
/// px apart and from the edges, on a plain ground of their mean colour: nothing is resized, so
/// a drone pass over the wall sees each photo's cracks as the photo shows them. A photo's
/// transparent parts get the ground too.
pub fn pack(mut sources: Vec<SourcePhoto>, gap: u32) -> anyhow::Result<Composite> {
    anyhow::ensure!(!sources.is_empty(), "no source photos");
    sources.sort_by(|a, b| {
        b.image
            .height()
            .cmp(&a.image.height())
            .then_with(|| a.name.cmp(&b.name))
    });
    let area: f64 = sources
        .iter()
        .map(|s| f64::from(s.image.width()) * f64::from(s.image.height()))
        .sum();
    let widest = sources.iter().map(|s| s.image.width()).max().unwrap_or(1);
    // Shelves about as wide as the packed wall is tall.
    let shelf = widest.max((area * 1.5).sqrt() as u32);
    let mut pieces = Vec::with_capacity(sources.len());
    let (mut x, mut y, mut row_h, mut width) = (gap, gap, 0u32, 0u32);
    for s in &sources {
        let (w, h) = s.image.dimensions();
        if x > gap && x + w > gap + shelf {
            x = gap;
            y += row_h + gap;
            row_h = 0;
        }
        pieces.push([x, y, w, h]);
        x += w + gap;
        width = width.max(x);
        row_h = row_h.max(h);
    }
    let height = y + row_h + gap;
    anyhow::ensure!(
        u64::from(width) * u64::from(height) <= 400_000_000,
        "the packed wall would be {width}×{height} px"
    );
    let mut sum = [0f64; 3];
    let mut n = 0f64;
    let shows = |s: &SourcePhoto, x: u32, y: u32| {
        s.covered.as_ref().is_none_or(|c| c.get_pixel(x, y)[0] > 0)
    };
    for s in &sources {
        for (x, y, p) in s.image.enumerate_pixels() {
            if shows(s, x, y) {
                for c in 0..3 {
                    sum[c] += f64::from(p[c]);
                }
                n += 1.0;
            }
        }
    }
    anyhow::ensure!(n > 0.0, "the source photos are all transparent");
    let ground = image::Rgb(sum.map(|v| (v / n).round() as u8));
    let mut image = RgbImage::from_pixel(width, height, ground);
    let mut crack = vec![false; width as usize * height as usize];
    let mut covered = vec![false; width as usize * height as usize];
    for (s, &[px, py, _, _]) in sources.iter().zip(&pieces) {
        for (x, y, p) in s.image.enumerate_pixels() {
            if !shows(s, x, y) {
                continue;
            }
            let i = (py + y) as usize * width as usize + (px + x) as usize;
            image.put_pixel(px + x, py + y, *p);
            covered[i] = true;
            crack[i] = s.cracks.get_pixel(x, y)[0] >= 128;
        }
    }
    let labels = components(&crack, width, height)?;
    Ok(Composite {
        image,
        labels,
        scale: 1.0,
        sources_used: sources.len(),
        pieces,
        covered,
    })
}

/// Connected components of the crack pixels, bridging gaps of up to 2 px (line-wise labels of
/// thin cracks break up); components under `MIN_CRACK_PIXELS` are dropped. Ids start at 1.
fn components(crack: &[bool], width: u32, height: u32) -> anyhow::Result<Vec<u16>> {
    let (w, h) = (width as i64, height as i64);
    let mut labels = vec![0u16; crack.len()];
    let mut next: u32 = 1;
    let mut stack = Vec::new();
    let mut members = Vec::new();
    for start in 0..crack.len() {
        if !crack[start] || labels[start] != 0 {
            continue;
        }
        anyhow::ensure!(next <= u32::from(u16::MAX), "more than 65535 cracks");
        let id = next as u16;
        labels[start] = id;
        stack.push(start);
        members.clear();
        while let Some(i) = stack.pop() {
            members.push(i);
            let (x, y) = ((i as i64) % w, (i as i64) / w);
            for dy in -2..=2 {
                for dx in -2..=2 {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w || ny >= h {
                        continue;
                    }
                    let j = (ny * w + nx) as usize;
                    if crack[j] && labels[j] == 0 {
                        labels[j] = id;
                        stack.push(j);
                    }
                }
            }
        }
        if members.len() < MIN_CRACK_PIXELS {
            for &i in &members {
                labels[i] = u16::MAX;
            }
        } else {
            next += 1;
        }
    }
    for l in &mut labels {
        if *l == u16::MAX {
            *l = 0;
        }
    }
    Ok(labels)
}

/// Each crack's visibility cells (centres, surface pixels), indexed by label - 1.
pub fn crack_cells(labels: &[u16], width: u32) -> Vec<Vec<(f64, f64)>> {
    let mut cells: Vec<std::collections::BTreeSet<(u32, u32)>> = Vec::new();
    for (i, &l) in labels.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let k = usize::from(l) - 1;
        if cells.len() <= k {
            cells.resize_with(k + 1, Default::default);
        }
        let (x, y) = (i as u32 % width, i as u32 / width);
        cells[k].insert((x / CELL, y / CELL));
    }
    cells
        .into_iter()
        .map(|set| {
            set.into_iter()
                .map(|(cx, cy)| {
                    (
                        f64::from(cx * CELL) + f64::from(CELL) / 2.0,
                        f64::from(cy * CELL) + f64::from(CELL) / 2.0,
                    )
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests;

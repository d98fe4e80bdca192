//! Binary masks as COCO stores them: compressed RLE (pycocotools-compatible) or polygons, the
//! full mask of a photo and the crop of a detection's box.

use super::*;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MaskError {
    #[error("RLE size {rle:?} does not match the image size {image:?}")]
    SizeMismatch { rle: [u32; 2], image: [u32; 2] },
    #[error("RLE counts are malformed: {0}")]
    BadCounts(String),
    #[error("a polygon needs at least 3 points with finite coordinates")]
    BadPolygon,
    #[error("a polygon point ({0}, {1}) lies more than an image size outside the {2}×{3} image")]
    PolygonOutside(f64, f64, u32, u32),
    #[error("the image is too large for a mask ({0} pixels)")]
    TooLarge(u64),
}

/// A binary mask, row-major, one byte per pixel (0 or 1).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

/// Masks larger than this are refused rather than allocated (a hostile size field).
pub const MAX_MASK_PIXELS: u64 = 200_000_000;

impl Mask {
    pub fn new(width: u32, height: u32) -> Result<Self, MaskError> {
        let pixels = u64::from(width) * u64::from(height);
        if pixels > MAX_MASK_PIXELS {
            return Err(MaskError::TooLarge(pixels));
        }
        Ok(Self {
            width,
            height,
            data: vec![0; pixels as usize],
        })
    }

    pub fn get(&self, x: u32, y: u32) -> bool {
        self.data[(y * self.width + x) as usize] != 0
    }

    pub fn set(&mut self, x: u32, y: u32) {
        self.data[(y * self.width + x) as usize] = 1;
    }

    pub fn area(&self) -> u64 {
        self.data.iter().map(|&v| u64::from(v)).sum()
    }

    /// Length of a thin region, estimated as half its boundary (exact for a 1-px line).
    pub fn approx_length(&self) -> f64 {
        let (w, h) = (self.width as i64, self.height as i64);
        let on = |x: i64, y: i64| {
            x >= 0 && y >= 0 && x < w && y < h && self.data[(y * w + x) as usize] != 0
        };
        let mut boundary = 0u64;
        for y in 0..h {
            for x in 0..w {
                if on(x, y) && !(on(x - 1, y) && on(x + 1, y) && on(x, y - 1) && on(x, y + 1)) {
                    boundary += 1;
                }
            }
        }
        boundary as f64 / 2.0
    }

    /// `[x, y, w, h]` of the set pixels, None when empty.
    pub fn bbox(&self) -> Option<[u32; 4]> {
        let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
        for y in 0..self.height {
            let row = &self.data[(y * self.width) as usize..((y + 1) * self.width) as usize];
            if let Some(first) = row.iter().position(|&v| v != 0) {
                let last = row.iter().rposition(|&v| v != 0).unwrap_or(first);
                x0 = x0.min(first as u32);
                x1 = x1.max(last as u32);
                y0 = y0.min(y);
                y1 = y;
            }
        }
        (x0 != u32::MAX).then(|| [x0, y0, x1 - x0 + 1, y1 - y0 + 1])
    }

    /// COCO compressed RLE: column-major runs, starting with a run of zeros.
    pub fn to_rle(&self) -> String {
        let mut counts = Vec::new();
        let mut current = 0u8;
        let mut run = 0u32;
        for x in 0..self.width {
            for y in 0..self.height {
                let v = self.data[(y * self.width + x) as usize];
                if v != current {
                    counts.push(run);
                    run = 0;
                    current = v;
                }
                run += 1;
            }
        }
        counts.push(run);
        encode_counts(&counts)
    }

    pub fn from_rle(size: [u32; 2], counts: &str) -> Result<Self, MaskError> {
        let counts: Vec<u64> = decode_counts(counts)?.into_iter().map(u64::from).collect();
        Mask::from_runs(size, &counts)
    }

    /// Decodes uncompressed COCO RLE: run lengths, column-major, starting with a run of zeros;
    /// they must cover the `[height, width]` mask exactly.
    pub fn from_runs(size: [u32; 2], counts: &[u64]) -> Result<Self, MaskError> {
        let [h, w] = size;
        let mut mask = Mask::new(w, h)?;
        let total = u64::from(w) * u64::from(h);
        let sum = counts.iter().fold(0u64, |a, &c| a.saturating_add(c));
        if sum != total {
            return Err(MaskError::BadCounts(format!(
                "runs cover {sum} pixels, the mask has {total}"
            )));
        }
        let mut i = 0u64;
        for (n, &c) in counts.iter().enumerate() {
            if n % 2 == 1 {
                for k in i..i + c {
                    let (x, y) = ((k / u64::from(h)) as u32, (k % u64::from(h)) as u32);
                    mask.set(x, y);
                }
            }
            i += c;
        }
        Ok(mask)
    }

    /// Fills polygons (even-odd rule, pixel centres), as COCO polygon segmentations.
    pub fn from_polygons(
        width: u32,
        height: u32,
        polygons: &[Vec<f64>],
    ) -> Result<Self, MaskError> {
        let mut mask = Mask::new(width, height)?;
        for poly in polygons {
            if poly.len() < 6 || poly.len() % 2 != 0 || poly.iter().any(|v| !v.is_finite()) {
                return Err(MaskError::BadPolygon);
            }
            let points: Vec<(f64, f64)> = poly.chunks(2).map(|p| (p[0], p[1])).collect();
            // Annotation tools overshoot the border by a little; a point a whole image away
            // is not an annotation of this image.
            let (w, h) = (f64::from(width), f64::from(height));
            if let Some(&(x, y)) = points
                .iter()
                .find(|(x, y)| *x < -w || *x > 2.0 * w || *y < -h || *y > 2.0 * h)
            {
                return Err(MaskError::PolygonOutside(x, y, width, height));
            }
            for y in 0..height {
                let cy = f64::from(y) + 0.5;
                let mut xs = Vec::new();
                for i in 0..points.len() {
                    let (a, b) = (points[i], points[(i + 1) % points.len()]);
                    if (a.1 <= cy) != (b.1 <= cy) {
                        xs.push(a.0 + (cy - a.1) / (b.1 - a.1) * (b.0 - a.0));
                    }
                }
                xs.sort_by(f64::total_cmp);
                for pair in xs.chunks(2) {
                    if let [x0, x1] = pair {
                        let start = (x0 - 0.5).ceil().max(0.0) as u32;
                        let end = ((x1 - 0.5).floor()).min(f64::from(width) - 1.0);
                        if end < 0.0 {
                            continue;
                        }
                        for x in start..=(end as u32) {
                            mask.set(x, y);
                        }
                    }
                }
            }
        }
        Ok(mask)
    }

    /// The mask of a segmentation on an image of `width`×`height`.
    pub fn from_segmentation(
        seg: &Segmentation,
        width: u32,
        height: u32,
    ) -> Result<Self, MaskError> {
        match seg {
            Segmentation::Rle { size, .. } | Segmentation::UncompressedRle { size, .. }
                if *size != [height, width] =>
            {
                Err(MaskError::SizeMismatch {
                    rle: *size,
                    image: [height, width],
                })
            }
            Segmentation::Rle { size, counts } => Mask::from_rle(*size, counts),
            Segmentation::UncompressedRle { size, counts } => Mask::from_runs(*size, counts),
            Segmentation::Polygons(polys) => Mask::from_polygons(width, height, polys),
        }
    }
}

/// COCO compressed RLE of a `width`×`height` mask whose set pixels all lie in the crop
/// `[x0, y0, w, h]` (row-major, 0 or 1), without building the full-size mask.
pub fn rle_of_crop(width: u32, height: u32, [x0, y0, w, h]: [u32; 4], crop: &[u8]) -> String {
    let mut counts: Vec<u32> = Vec::new();
    let mut current = 0u8;
    let mut run = 0u64;
    let mut push = |value: u8, n: u64, counts: &mut Vec<u32>| {
        if n == 0 {
            return;
        }
        if value != current {
            counts.push(run as u32);
            run = 0;
            current = value;
        }
        run += n;
    };
    push(0, u64::from(x0) * u64::from(height), &mut counts);
    for x in 0..w {
        push(0, u64::from(y0), &mut counts);
        for y in 0..h {
            push(crop[(y * w + x) as usize].min(1), 1, &mut counts);
        }
        push(0, u64::from(height - y0 - h), &mut counts);
    }
    push(
        0,
        u64::from(width - x0 - w) * u64::from(height),
        &mut counts,
    );
    counts.push(run as u32);
    encode_counts(&counts)
}

/// A dilated mask, cropped to its bounding box.
pub struct MaskCrop {
    pub x0: i64,
    pub y0: i64,
    pub w: i64,
    pub h: i64,
    pub data: Vec<u8>,
    pub area: u64,
}

impl MaskCrop {
    pub fn dilated(mask: &Mask, r: i64) -> Option<Self> {
        Some(Self::dilated_in(mask, mask.bbox()?, r))
    }

    /// [`MaskCrop::dilated`] for a mask whose bounding box (x, y, w, h) is known already.
    pub fn dilated_in(mask: &Mask, [bx, by, bw, bh]: [u32; 4], r: i64) -> Self {
        let (mw, mh) = (i64::from(mask.width), i64::from(mask.height));
        let x0 = (i64::from(bx) - r).max(0);
        let y0 = (i64::from(by) - r).max(0);
        let x1 = (i64::from(bx + bw) + r).min(mw);
        let y1 = (i64::from(by + bh) + r).min(mh);
        let (w, h) = (x1 - x0, y1 - y0);
        let mut data = vec![0u8; (w * h) as usize];
        let disk: Vec<(i64, i64)> = (-r..=r)
            .flat_map(|dy| (-r..=r).map(move |dx| (dx, dy)))
            .filter(|(dx, dy)| dx * dx + dy * dy <= r * r)
            .collect();
        let on =
            |x: i64, y: i64| x >= 0 && y >= 0 && x < mw && y < mh && mask.get(x as u32, y as u32);
        for y in i64::from(by)..i64::from(by + bh) {
            for x in i64::from(bx)..i64::from(bx + bw) {
                if !on(x, y) {
                    continue;
                }
                // Interior pixels add nothing beyond themselves: stamp the disk on edges only.
                let edge = !(on(x - 1, y) && on(x + 1, y) && on(x, y - 1) && on(x, y + 1));
                let stamp: &[(i64, i64)] = if edge { &disk } else { &[(0, 0)] };
                for (dx, dy) in stamp {
                    let (px, py) = (x + dx - x0, y + dy - y0);
                    if px >= 0 && py >= 0 && px < w && py < h {
                        data[(py * w + px) as usize] = 1;
                    }
                }
            }
        }
        let area = data.iter().map(|&v| u64::from(v)).sum();
        Self {
            x0,
            y0,
            w,
            h,
            data,
            area,
        }
    }

    /// Whether the point (full-image pixels) falls on the dilated mask.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (px, py) = (x.floor() as i64 - self.x0, y.floor() as i64 - self.y0);
        px >= 0
            && py >= 0
            && px < self.w
            && py < self.h
            && self.data[(py * self.w + px) as usize] != 0
    }

    pub fn intersection(&self, other: &MaskCrop) -> u64 {
        let x0 = self.x0.max(other.x0);
        let y0 = self.y0.max(other.y0);
        let x1 = (self.x0 + self.w).min(other.x0 + other.w);
        let y1 = (self.y0 + self.h).min(other.y0 + other.h);
        let mut n = 0;
        for y in y0..y1 {
            for x in x0..x1 {
                let a = self.data[((y - self.y0) * self.w + (x - self.x0)) as usize];
                let b = other.data[((y - other.y0) * other.w + (x - other.x0)) as usize];
                n += u64::from(a & b);
            }
        }
        n
    }
}

pub(crate) fn encode_counts(counts: &[u32]) -> String {
    let mut out = String::new();
    for (i, &c) in counts.iter().enumerate() {
        let mut x = i64::from(c);
        if i > 2 {
            x -= i64::from(counts[i - 2]);
        }
        loop {
            let mut c = (x & 0x1f) as u8;
            x >>= 5;
            let more = if c & 0x10 != 0 { x != -1 } else { x != 0 };
            if more {
                c |= 0x20;
            }
            out.push((c + 48) as char);
            if !more {
                break;
            }
        }
    }
    out
}

pub(crate) fn decode_counts(s: &str) -> Result<Vec<u32>, MaskError> {
    let bytes = s.as_bytes();
    let mut counts: Vec<u32> = Vec::new();
    let mut p = 0;
    while p < bytes.len() {
        let mut x: i64 = 0;
        let mut k = 0;
        loop {
            let Some(&byte) = bytes.get(p) else {
                return Err(MaskError::BadCounts(
                    "the string ends inside a number".into(),
                ));
            };
            if !(48..48 + 64).contains(&byte) {
                return Err(MaskError::BadCounts(format!(
                    "unexpected character {:?}",
                    byte as char
                )));
            }
            // Seven characters hold 35 bits, more than any run of a u32 count or its
            // difference needs; a longer number would shift past the i64 (found by fuzzing).
            if k == 7 {
                return Err(MaskError::BadCounts(
                    "a number longer than 7 characters".into(),
                ));
            }
            let c = i64::from(byte - 48);
            x |= (c & 0x1f) << (5 * k);
            p += 1;
            k += 1;
            if c & 0x20 == 0 {
                if c & 0x10 != 0 {
                    x |= -1i64 << (5 * k);
                }
                break;
            }
        }
        if counts.len() > 2 {
            x += i64::from(counts[counts.len() - 2]);
        }
        let c = u32::try_from(x)
            .map_err(|_| MaskError::BadCounts(format!("run length {x} is out of range")))?;
        counts.push(c);
    }
    Ok(counts)
}

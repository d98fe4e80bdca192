//! A photo with its detections drawn: outlines, a number beside each detection where it hides
//! no crack, and a legend.

use super::*;

/// The photo with its detections drawn, `width` pixels wide (the photo's own width if None).
/// No label covers a detection: each gets a small number beside one of its ends, on a spot that
/// no detection and no other number covers where the photo has one, and the numbers' labels
/// (class, score, length) are listed in a legend strip below the photo. The photo's pixels keep
/// their coordinates: the strip only adds rows at the bottom.
pub fn overlay(photo: &Mat, detections: &[Drawn], width: Option<u32>) -> Result<Mat> {
    let scale = width.map_or(1.0, |w| f64::from(w) / photo.cols() as f64);
    let mut canvas = shapes_on(photo, detections, scale)?;
    if detections.is_empty() {
        return Ok(canvas);
    }
    let text = (canvas.cols() as f64 / 1600.0).clamp(0.4, 1.2);
    // Reading order: top to bottom, then left to right, by each detection's first pixel.
    let mut order: Vec<(usize, (u32, u32))> = detections
        .iter()
        .enumerate()
        .filter_map(|(i, d)| d.mask.bbox().map(|[x, y, _, _]| (i, (y, x))))
        .collect();
    order.sort_by_key(|&(i, at)| (at, i));
    let mut taken = Occupancy::of(detections, scale, (canvas.cols(), canvas.rows()));
    let mut legend = Vec::with_capacity(order.len());
    for (n, &(i, _)) in order.iter().enumerate() {
        let d = &detections[i];
        let number = (n + 1).to_string();
        let size = tag_size(&number, text)?;
        let spot = taken.spot_beside(&ends_of(&d.mask, scale), size);
        tag(&mut canvas, &number, spot, class_colour(&d.class), text)?;
        taken.take(Rect::new(spot.0, spot.1, size.0, size.1));
        legend.push((number, d.label.clone(), class_colour(&d.class)));
    }
    with_legend(&canvas, &legend, text)
}

/// The photo scaled by `scale` with the detections' shapes drawn, and nothing else.
pub(crate) fn shapes_on(photo: &Mat, detections: &[Drawn], scale: f64) -> Result<Mat> {
    let mut canvas = resized(photo, scale)?;
    let whole = Rect::new(0, 0, photo.cols(), photo.rows());
    let mut shapes = Vec::new();
    for d in detections {
        let c = outlines(&d.mask, whole)?;
        shapes.push((
            placed(&c, (0.0, 0.0), scale, (0, 0)),
            class_colour(&d.class),
        ));
    }
    draw_shapes(&mut canvas, &shapes)?;
    Ok(canvas)
}

/// Where detections and placed numbers lie on the canvas: a spot for the next number.
pub(crate) struct Occupancy {
    width: i32,
    height: i32,
    /// 1 where a detection (grown by a few pixels) or a number is.
    cells: Vec<u8>,
}

impl Occupancy {
    fn of(detections: &[Drawn], scale: f64, (width, height): (i32, i32)) -> Self {
        let mut cells = vec![0u8; (width.max(0) * height.max(0)) as usize];
        let grow = 3i32;
        for d in detections {
            let Some([bx, by, bw, bh]) = d.mask.bbox() else {
                continue;
            };
            for y in by..by + bh {
                for x in bx..bx + bw {
                    if !d.mask.get(x, y) {
                        continue;
                    }
                    let (cx, cy) = ((f64::from(x) * scale) as i32, (f64::from(y) * scale) as i32);
                    for yy in (cy - grow).max(0)..(cy + grow + 1).min(height) {
                        for xx in (cx - grow).max(0)..(cx + grow + 1).min(width) {
                            cells[(yy * width + xx) as usize] = 1;
                        }
                    }
                }
            }
        }
        Self {
            width,
            height,
            cells,
        }
    }

    /// Covered cells of `r`, clipped; None when `r` leaves the canvas.
    fn covered(&self, r: Rect) -> Option<usize> {
        if r.x < 0 || r.y < 0 || r.x + r.width > self.width || r.y + r.height > self.height {
            return None;
        }
        Some(
            (r.y..r.y + r.height)
                .map(|y| {
                    let row = (y * self.width) as usize;
                    self.cells[row + r.x as usize..row + (r.x + r.width) as usize]
                        .iter()
                        .filter(|&&c| c != 0)
                        .count()
                })
                .sum(),
        )
    }

    fn take(&mut self, r: Rect) {
        for y in r.y.max(0)..(r.y + r.height).min(self.height) {
            for x in r.x.max(0)..(r.x + r.width).min(self.width) {
                self.cells[(y * self.width + x) as usize] = 1;
            }
        }
    }

    /// The top-left corner of a `size` box beside one of `ends`: the first of the spots around
    /// them that covers nothing, else the one covering least.
    fn spot_beside(&self, ends: &[(i32, i32)], (w, h): (i32, i32)) -> (i32, i32) {
        let gap = 5;
        let mut best: Option<((i32, i32), usize)> = None;
        for &(x, y) in ends {
            for (dx, dy) in [
                (-w - gap, -h - gap),
                (gap, -h - gap),
                (-w - gap, gap),
                (gap, gap),
                (-w - 2 * gap, -h / 2),
                (2 * gap, -h / 2),
            ] {
                let at = (x + dx, y + dy);
                let Some(c) = self.covered(Rect::new(at.0, at.1, w, h)) else {
                    continue;
                };
                if c == 0 {
                    return at;
                }
                if best.is_none_or(|(_, b)| c < b) {
                    best = Some((at, c));
                }
            }
        }
        best.map_or_else(
            || {
                let (x, y) = ends.first().copied().unwrap_or((0, 0));
                (
                    x.clamp(0, (self.width - w).max(0)),
                    y.clamp(0, (self.height - h).max(0)),
                )
            },
            |(at, _)| at,
        )
    }
}

/// A mask's extreme pixels (top, bottom, left, right) on the canvas: where a crack ends.
pub(crate) fn ends_of(mask: &Mask, scale: f64) -> Vec<(i32, i32)> {
    let Some([bx, by, bw, bh]) = mask.bbox() else {
        return Vec::new();
    };
    let row = |y: u32| (bx..bx + bw).find(|&x| mask.get(x, y)).map(|x| (x, y));
    let col = |x: u32| (by..by + bh).find(|&y| mask.get(x, y)).map(|y| (x, y));
    [row(by), row(by + bh - 1), col(bx), col(bx + bw - 1)]
        .into_iter()
        .flatten()
        .map(|(x, y)| ((f64::from(x) * scale) as i32, (f64::from(y) * scale) as i32))
        .collect()
}

/// `canvas` with a strip below it listing each number and its label, in columns.
pub(crate) fn with_legend(
    canvas: &Mat,
    rows: &[(String, String, Scalar)],
    size: f64,
) -> Result<Mat> {
    let mut widest = 0;
    let mut line = 0;
    for (number, text, _) in rows {
        let (nw, nh) = tag_size(number, size)?;
        let (tw, th) = tag_size(text, size)?;
        widest = widest.max(nw + tw + 8);
        line = line.max(nh.max(th) + 4);
    }
    let pad = 6;
    let columns = ((canvas.cols() - pad) / (widest + pad)).max(1) as usize;
    let lines = rows.len().div_ceil(columns) as i32;
    let height = canvas.rows() + pad + lines * line + pad;
    let mut out =
        Mat::new_rows_cols_with_default(height, canvas.cols(), canvas.typ(), Scalar::all(250.0))?;
    canvas.copy_to(&mut Mat::roi_mut(
        &mut out,
        Rect::new(0, 0, canvas.cols(), canvas.rows()),
    )?)?;
    for (k, (number, text, colour)) in rows.iter().enumerate() {
        let x = pad + (k % columns) as i32 * (widest + pad);
        let y = canvas.rows() + pad + (k / columns) as i32 * line;
        let (nw, _) = tag_size(number, size)?;
        tag(&mut out, number, (x, y), *colour, size)?;
        let mut baseline = 0;
        let t = imgproc::get_text_size(text, FONT, size, 1, &mut baseline)?;
        imgproc::put_text(
            &mut out,
            text,
            Point::new(x + nw + 6, y + 3 + t.height),
            FONT,
            size,
            Scalar::all(30.0),
            1,
            imgproc::LINE_AA,
            false,
        )?;
    }
    Ok(out)
}

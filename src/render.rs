//! Pictures for inspectors: a photo with its detections drawn, a chain's occurrences side by
//! side with the keypoint matches that joined them (the paper's Fig. 1), and a verified photo
//! pair with its inliers. Drawn with OpenCV on the CPU pool; callers bound size and time.

use std::path::Path;

use opencv::core::{Mat, Point, Rect, Scalar, Size, Vector, CV_8UC1, CV_8UC3};
use opencv::prelude::*;
use opencv::{core, imgcodecs, imgproc};

use crate::chains::Joined;
use crate::coco::Mask;
use crate::store::matches::PointPair;
use crate::vision::decode;
use crate::vision::geometry::{apply, Mat3};

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("the photo could not be read: {0}")]
    Photo(String),
}

type Result<T> = std::result::Result<T, RenderError>;

/// Output encodings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    Png,
    Jpeg,
}

impl Encoding {
    pub fn extension(self) -> &'static str {
        match self {
            Encoding::Png => "png",
            Encoding::Jpeg => "jpg",
        }
    }
    pub fn mime(self) -> &'static str {
        match self {
            Encoding::Png => "image/png",
            Encoding::Jpeg => "image/jpeg",
        }
    }
}

/// One detection to draw: its full-photo mask and label.
pub struct Drawn {
    pub class: String,
    pub mask: Mask,
    pub label: String,
}

/// BGR colour of a class: fixed for the known classes, a stable pick from a palette otherwise.
pub fn class_colour(class: &str) -> Scalar {
    match class {
        "crack" => Scalar::new(40.0, 40.0, 235.0, 0.0),
        "corrosion" => Scalar::new(0.0, 140.0, 255.0, 0.0),
        "ruler" | "gauge" => Scalar::new(255.0, 220.0, 0.0, 0.0),
        "planking" => Scalar::new(180.0, 120.0, 200.0, 0.0),
        other => palette(other.bytes().fold(7usize, |h, b| h * 31 + b as usize)),
    }
}

fn palette(i: usize) -> Scalar {
    const P: [(f64, f64, f64); 8] = [
        (75.0, 180.0, 60.0),
        (48.0, 130.0, 245.0),
        (180.0, 30.0, 145.0),
        (240.0, 240.0, 70.0),
        (230.0, 50.0, 240.0),
        (60.0, 245.0, 210.0),
        (0.0, 128.0, 128.0),
        (255.0, 190.0, 220.0),
    ];
    let (b, g, r) = P[i % P.len()];
    Scalar::new(b, g, r, 0.0)
}

/// The upright photo as a BGR matrix, decoded within the pixel cap.
pub fn photo(path: &Path, orientation: Option<u16>, max_pixels: u64) -> Result<Mat> {
    let format = decode::sniff_file(path)
        .map_err(|e| RenderError::Photo(e.to_string()))?
        .ok_or_else(|| RenderError::Photo("unknown format".into()))?;
    let image =
        decode::decode(path, format, max_pixels).map_err(|e| RenderError::Photo(e.to_string()))?;
    let rgb = decode::orient(image, orientation).to_rgb8();
    let (w, h) = (rgb.width() as i32, rgb.height() as i32);
    let mut mat = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(0.0))?;
    mat.data_bytes_mut()?.copy_from_slice(rgb.as_raw());
    let mut bgr = Mat::default();
    imgproc::cvt_color_def(&mat, &mut bgr, imgproc::COLOR_RGB2BGR)?;
    Ok(bgr)
}

/// A uniform scale to `width` (never above the original size).
fn resized(src: &Mat, scale: f64) -> Result<Mat> {
    if (scale - 1.0).abs() < 1e-9 {
        return Ok(src.clone());
    }
    let size = Size::new(
        ((src.cols() as f64 * scale).round() as i32).max(1),
        ((src.rows() as f64 * scale).round() as i32).max(1),
    );
    let mut out = Mat::default();
    let interp = if scale < 1.0 {
        imgproc::INTER_AREA
    } else {
        imgproc::INTER_LINEAR
    };
    imgproc::resize(src, &mut out, size, 0.0, 0.0, interp)?;
    Ok(out)
}

/// The outlines of a mask, in photo pixels, limited to `window` (a photo-pixel rectangle).
fn outlines(mask: &Mask, window: Rect) -> Result<Vector<Vector<Point>>> {
    let mut contours = Vector::<Vector<Point>>::new();
    let Some([bx, by, bw, bh]) = mask.bbox() else {
        return Ok(contours);
    };
    let x0 = (bx as i32).max(window.x);
    let y0 = (by as i32).max(window.y);
    let x1 = ((bx + bw) as i32).min(window.x + window.width);
    let y1 = ((by + bh) as i32).min(window.y + window.height);
    if x1 <= x0 || y1 <= y0 {
        return Ok(contours);
    }
    // One pixel of border so shapes touching the crop edge still close.
    let (w, h) = (x1 - x0 + 2, y1 - y0 + 2);
    let mut m = Mat::new_rows_cols_with_default(h, w, CV_8UC1, Scalar::all(0.0))?;
    {
        let data = m.data_bytes_mut()?;
        for y in y0..y1 {
            for x in x0..x1 {
                if mask.get(x as u32, y as u32) {
                    data[((y - y0 + 1) * w + (x - x0 + 1)) as usize] = 255;
                }
            }
        }
    }
    imgproc::find_contours(
        &m,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_SIMPLE,
        Point::new(x0 - 1, y0 - 1),
    )?;
    Ok(contours)
}

/// Maps photo-pixel contours onto a canvas: `(p - origin) * scale + at`.
fn placed(
    contours: &Vector<Vector<Point>>,
    origin: (f64, f64),
    scale: f64,
    at: (i32, i32),
) -> Vector<Vector<Point>> {
    contours
        .iter()
        .map(|c| {
            c.iter()
                .map(|p| {
                    Point::new(
                        ((p.x as f64 - origin.0) * scale).round() as i32 + at.0,
                        ((p.y as f64 - origin.1) * scale).round() as i32 + at.1,
                    )
                })
                .collect()
        })
        .collect()
}

/// Fills translucently and outlines, in the class colour.
fn draw_shapes(canvas: &mut Mat, shapes: &[(Vector<Vector<Point>>, Scalar)]) -> Result<()> {
    let mut layer = canvas.clone();
    for (contours, colour) in shapes {
        imgproc::fill_poly(
            &mut layer,
            contours,
            *colour,
            imgproc::LINE_8,
            0,
            Point::new(0, 0),
        )?;
    }
    let mut blended = Mat::default();
    core::add_weighted(&layer, 0.35, &*canvas, 0.65, 0.0, &mut blended, -1)?;
    *canvas = blended;
    for (contours, colour) in shapes {
        imgproc::draw_contours(
            canvas,
            contours,
            -1,
            *colour,
            2,
            imgproc::LINE_AA,
            &core::no_array(),
            i32::MAX,
            Point::new(0, 0),
        )?;
    }
    Ok(())
}

const FONT: i32 = imgproc::FONT_HERSHEY_SIMPLEX;

/// The white line of text across the top band of a view.
fn heading_line(canvas: &mut Mat, text: &str) -> Result<()> {
    imgproc::put_text(
        canvas,
        text,
        Point::new(GAP, 23),
        FONT,
        0.6,
        Scalar::all(255.0),
        1,
        imgproc::LINE_AA,
        false,
    )?;
    Ok(())
}

/// One keypoint match: a line with a dot at each end.
fn match_line(canvas: &mut Mat, a: Point, b: Point, colour: Scalar) -> Result<()> {
    imgproc::line(canvas, a, b, colour, 1, imgproc::LINE_AA, 0)?;
    for q in [a, b] {
        imgproc::circle(canvas, q, 3, colour, imgproc::FILLED, imgproc::LINE_AA, 0)?;
    }
    Ok(())
}

/// A text label on a filled box; `at` is the top-left corner. Returns the box height.
fn label(canvas: &mut Mat, text: &str, at: (i32, i32), colour: Scalar, size: f64) -> Result<i32> {
    let mut baseline = 0;
    let t = imgproc::get_text_size(text, FONT, size, 1, &mut baseline)?;
    let pad = 3;
    let x = at.0.clamp(0, (canvas.cols() - t.width - 2 * pad).max(0));
    let y =
        at.1.clamp(0, (canvas.rows() - t.height - baseline - 2 * pad).max(0));
    let rect = Rect::new(x, y, t.width + 2 * pad, t.height + baseline + 2 * pad);
    imgproc::rectangle(canvas, rect, colour, imgproc::FILLED, imgproc::LINE_8, 0)?;
    let luma = 0.114 * colour[0] + 0.587 * colour[1] + 0.299 * colour[2];
    let ink = if luma > 140.0 {
        Scalar::all(0.0)
    } else {
        Scalar::all(255.0)
    };
    imgproc::put_text(
        canvas,
        text,
        Point::new(x + pad, y + pad + t.height),
        FONT,
        size,
        ink,
        1,
        imgproc::LINE_AA,
        false,
    )?;
    Ok(rect.height)
}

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
fn shapes_on(photo: &Mat, detections: &[Drawn], scale: f64) -> Result<Mat> {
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
struct Occupancy {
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
fn ends_of(mask: &Mask, scale: f64) -> Vec<(i32, i32)> {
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

fn tag_size(text: &str, size: f64) -> Result<(i32, i32)> {
    let mut baseline = 0;
    let t = imgproc::get_text_size(text, FONT, size, 1, &mut baseline)?;
    Ok((t.width + 6, t.height + baseline + 6))
}

/// A number on a filled box with a thin dark border, top-left at `at`.
fn tag(canvas: &mut Mat, text: &str, at: (i32, i32), colour: Scalar, size: f64) -> Result<()> {
    let (w, h) = tag_size(text, size)?;
    label(canvas, text, at, colour, size)?;
    let rect = Rect::new(at.0, at.1, w, h);
    imgproc::rectangle(canvas, rect, Scalar::all(20.0), 1, imgproc::LINE_8, 0)?;
    Ok(())
}

/// `canvas` with a strip below it listing each number and its label, in columns.
fn with_legend(canvas: &Mat, rows: &[(String, String, Scalar)], size: f64) -> Result<Mat> {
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

/// One occurrence of a chain, for the chain view.
pub struct Cell {
    /// The part of the photo shown, see [`crop_window`].
    pub crop: Mat,
    /// Where `crop` lies in the photo.
    pub window: Rect,
    /// The detection's mask over the whole photo.
    pub mask: Mask,
    pub class: String,
    pub caption: Vec<String>,
    /// An earlier survey's occurrence (the index of its cell) and the homography from its
    /// photo to this one: its outline is drawn faintly here, so growth shows.
    pub earlier: Option<(usize, Mat3)>,
}

impl Cell {
    /// The occurrence whose `mask` lies on `photo`: the part of the photo around it (see
    /// [`crop_window`]). Only the crop is kept: a dozen full drone photos would not fit in
    /// memory.
    pub fn of_photo(
        photo: &Mat,
        mask: Mask,
        class: String,
        caption: Vec<String>,
        earlier: Option<(usize, Mat3)>,
    ) -> Result<Self> {
        let window = crop_window(&mask, photo.cols(), photo.rows());
        Ok(Self {
            crop: Mat::roi(photo, window)?.try_clone()?,
            window,
            mask,
            class,
            caption,
            earlier,
        })
    }

    /// The crop scaled by `scale` with the defect outlined (filled translucently), and first,
    /// under it, `carried`: an earlier outline in this crop's pixels, thin white on a dark edge
    /// so that it shows on light and dark surfaces.
    fn drawn(&self, scale: f64, carried: Option<&Vector<Vector<Point>>>) -> Result<Mat> {
        let mut small = resized(&self.crop, scale)?;
        if let Some(carried) = carried {
            for (colour, width) in [(Scalar::all(30.0), 3), (Scalar::all(245.0), 1)] {
                imgproc::polylines(
                    &mut small,
                    carried,
                    true,
                    colour,
                    width,
                    imgproc::LINE_AA,
                    0,
                )?;
            }
        }
        let win = self.window;
        let contours = outlines(&self.mask, win)?;
        draw_shapes(
            &mut small,
            &[(
                placed(
                    &contours,
                    (f64::from(win.x), f64::from(win.y)),
                    scale,
                    (0, 0),
                ),
                class_colour(&self.class),
            )],
        )?;
        Ok(small)
    }
}

/// A defect match between two cells, with the keypoint matches that voted.
pub struct Link {
    pub a: usize,
    pub b: usize,
    pub points: Vec<PointPair>,
    /// How many keypoint matches voted for it (`points` may hold fewer).
    pub votes: i64,
}

/// What the chain view drew of the links.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Drawing {
    /// Links drawn: those of the spanning tree between neighbouring cells.
    pub links: usize,
    /// Match lines drawn, at most [`LINES_PER_LINK`] per drawn link.
    pub lines: usize,
}

const CELL: i32 = 360;
const CAPTION: i32 = 46;
const GAP: i32 = 8;
const HEADER: i32 = 34;
const FOOTER: i32 = 44;
const COLUMNS: usize = 4;
/// Lines drawn per defect match at most.
pub const LINES_PER_LINK: usize = 15;

/// The photo-pixel window shown for an occurrence: its box with a margin, kept in the photo.
pub fn crop_window(mask: &Mask, photo_width: i32, photo_height: i32) -> Rect {
    let [x, y, w, h] = mask.bbox().unwrap_or([0, 0, mask.width, mask.height]);
    let side = f64::from(w.max(h));
    let margin = (side * 0.25).max(48.0);
    let side = (side + 2.0 * margin).min(f64::from(photo_width.max(photo_height)));
    let (cx, cy) = (
        f64::from(x) + f64::from(w) / 2.0,
        f64::from(y) + f64::from(h) / 2.0,
    );
    let half = side / 2.0;
    let x0 = (cx - half).max(0.0);
    let y0 = (cy - half).max(0.0);
    let x1 = (cx + half).min(f64::from(photo_width));
    let y1 = (cy + half).min(f64::from(photo_height));
    Rect::new(
        x0 as i32,
        y0 as i32,
        ((x1 - x0) as i32).max(1),
        ((y1 - y0) as i32).max(1),
    )
}

/// An occurrence's crop (see [`crop_window`]) scaled to fit a `side`-pixel square and centred
/// on it, its defect outlined: the chain's picture in a table.
pub fn thumbnail(cell: &Cell, side: u32) -> Result<Mat> {
    let win = cell.window;
    let scale = f64::from(side) / f64::from(win.width.max(win.height).max(1));
    let small = cell.drawn(scale, None)?;
    let side = side as i32;
    let mut square =
        Mat::new_rows_cols_with_default(side, side, CV_8UC3, Scalar::new(40.0, 36.0, 32.0, 0.0))?;
    let (w, h) = (small.cols().min(side), small.rows().min(side));
    Mat::roi(&small, Rect::new(0, 0, w, h))?.copy_to(&mut Mat::roi_mut(
        &mut square,
        Rect::new((side - w) / 2, (side - h) / 2, w, h),
    )?)?;
    Ok(square)
}

/// Whether cells `a` and `b` sit side by side in the chain view's rows, or one above the other.
fn neighbours(a: usize, b: usize) -> bool {
    let (lo, hi) = (a.min(b), a.max(b));
    (hi == lo + 1 && lo / COLUMNS == hi / COLUMNS) || hi == lo + COLUMNS
}

/// The links the chain view draws: a spanning tree (a forest where the matches leave the
/// chain's shown cells apart) that takes links between neighbouring cells first, the most
/// votes first, and then of the tree only the links between neighbours. Indices into `links`.
pub fn drawn_links(cells: usize, links: &[Link]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..links.len())
        .filter(|&k| links[k].a < cells && links[k].b < cells && links[k].a != links[k].b)
        .collect();
    order.sort_by_key(|&k| {
        let l = &links[k];
        (
            !neighbours(l.a, l.b),
            std::cmp::Reverse(l.votes),
            l.a.min(l.b),
            k,
        )
    });
    let mut joined = Joined::new(cells);
    let mut out = Vec::new();
    for k in order {
        if joined.join(links[k].a, links[k].b) && neighbours(links[k].a, links[k].b) {
            out.push(k);
        }
    }
    out.sort_unstable();
    out
}

/// The chain's occurrences in rows, in the order given (capture order), each crop centred on
/// its defect at one common scale (unless that would leave some crop under a third of its
/// cell) and outlined, the earlier survey's outline faint where a homography places it, and a
/// caption under each. Match lines, at most [`LINES_PER_LINK`] per link, join neighbouring
/// cells only, along the spanning tree of [`drawn_links`], each drawn link tagged with its
/// votes; a footer says what the lines are.
pub fn chain_view(
    title: &str,
    cells: &[Cell],
    links: &[Link],
    more: usize,
) -> Result<(Mat, Drawing)> {
    let n = cells.len().max(1);
    let cols = n.min(COLUMNS) as i32;
    let rows = n.div_ceil(COLUMNS) as i32;
    let width = (cols * CELL + (cols + 1) * GAP).max(640);
    let height = HEADER + rows * (CELL + CAPTION + GAP) + GAP + FOOTER;
    let mut canvas = Mat::new_rows_cols_with_default(
        height,
        width,
        CV_8UC3,
        Scalar::new(40.0, 36.0, 32.0, 0.0),
    )?;
    let windows: Vec<Rect> = cells.iter().map(|c| c.window).collect();
    let largest = windows
        .iter()
        .map(|w| w.width.max(w.height))
        .max()
        .unwrap_or(1) as f64;
    let common = f64::from(CELL) / largest;
    // One scale for all unless it would shrink some crop below a third of its cell.
    let same = windows
        .iter()
        .all(|w| f64::from(w.width.max(w.height)) * common >= f64::from(CELL) / 3.0);
    let mut placement = Vec::with_capacity(cells.len());
    for (i, (cell, win)) in cells.iter().zip(&windows).enumerate() {
        let scale = if same {
            common
        } else {
            f64::from(CELL) / f64::from(win.width.max(win.height))
        };
        // The outlines are drawn on the crop, which then goes into its cell once.
        let origin = (f64::from(win.x), f64::from(win.y));
        let carried = match &cell.earlier {
            Some((j, h)) => match cells.get(*j) {
                Some(e) => Some(carried_outline(&e.mask, h, origin, scale)?),
                None => None,
            },
            None => None,
        };
        let small = cell.drawn(scale, carried.as_ref())?;
        let (x0, y0) = cell_origin(i);
        let cx = x0 + (CELL - small.cols()) / 2;
        let cy = y0 + (CELL - small.rows()) / 2;
        small.copy_to(&mut Mat::roi_mut(
            &mut canvas,
            Rect::new(cx, cy, small.cols(), small.rows()),
        )?)?;
        let text_y = y0 + CELL + 4;
        for (k, line) in cell.caption.iter().take(2).enumerate() {
            imgproc::put_text(
                &mut canvas,
                line,
                Point::new(x0 + 2, text_y + 16 + 20 * k as i32),
                FONT,
                0.48,
                Scalar::all(235.0),
                1,
                imgproc::LINE_AA,
                false,
            )?;
        }
        placement.push((*win, scale, (cx, cy), (small.cols(), small.rows())));
    }
    // Match lines last, over the cells they join and the gap between them.
    let drawn = drawn_links(cells.len(), links);
    let mut drawing = Drawing { links: 0, lines: 0 };
    let mut tags = Vec::new();
    for (k, &l) in drawn.iter().enumerate() {
        let link = &links[l];
        let (Some(pa), Some(pb)) = (placement.get(link.a), placement.get(link.b)) else {
            continue;
        };
        let colour = palette(k + 3);
        let step = link.points.len().div_ceil(LINES_PER_LINK).max(1);
        let mut ends = Vec::new();
        for p in link.points.iter().step_by(step).take(LINES_PER_LINK) {
            let to_canvas =
                |(win, scale, at, size): &(Rect, f64, (i32, i32), (i32, i32)), x: f32, y: f32| {
                    let u = ((f64::from(x) - f64::from(win.x)) * scale).round() as i32;
                    let v = ((f64::from(y) - f64::from(win.y)) * scale).round() as i32;
                    (u >= 0 && v >= 0 && u < size.0 && v < size.1)
                        .then(|| Point::new(u + at.0, v + at.1))
                };
            let (Some(a), Some(b)) = (to_canvas(pa, p[0], p[1]), to_canvas(pb, p[2], p[3])) else {
                continue;
            };
            match_line(&mut canvas, a, b, colour)?;
            ends.push((a, b));
            drawing.lines += 1;
        }
        drawing.links += 1;
        // The votes, on the gap between the two cells, level with the lines.
        let votes = link.votes.to_string();
        let (ca, cb) = (cell_origin(link.a), cell_origin(link.b));
        let at = if ca.1 == cb.1 {
            let y = if ends.is_empty() {
                ca.1 + CELL / 2
            } else {
                ends.iter().map(|(a, b)| (a.y + b.y) / 2).sum::<i32>() / ends.len() as i32
            };
            (ca.0.max(cb.0) - GAP / 2, y)
        } else {
            // One above the other: at the right end of the upper cell's caption, clear of its
            // text.
            let (w, _) = tag_size(&votes, 0.45)?;
            (ca.0 + CELL - w / 2 - 2, ca.1.min(cb.1) + CELL + CAPTION / 2)
        };
        tags.push((votes, at, colour));
    }
    for (text, (x, y), colour) in &tags {
        let (w, h) = tag_size(text, 0.45)?;
        tag(&mut canvas, text, (x - w / 2, y - h / 2), *colour, 0.45)?;
    }
    let heading = if more > 0 {
        format!("{title}  (+{more} more not shown)")
    } else {
        title.to_string()
    };
    heading_line(&mut canvas, &heading)?;
    let matched = links
        .iter()
        .filter(|l| l.a < cells.len() && l.b < cells.len())
        .count();
    let footer = [
        format!(
            "Lines: up to {LINES_PER_LINK} of the keypoint matches that voted, on {} of {matched} matched pairs (a spanning tree, neighbours only); the tag counts the votes.",
            drawing.links
        ),
        format!(
            "Crops at {}{}",
            if same { "one common scale" } else { "their own scales (one common scale would hide the smallest)" },
            if cells.iter().any(|c| c.earlier.is_some()) {
                "; thin white outline: an earlier survey's occurrence, placed by the photos' homography."
            } else {
                "."
            }
        ),
    ];
    for (k, line) in footer.iter().enumerate() {
        imgproc::put_text(
            &mut canvas,
            line,
            Point::new(GAP, height - FOOTER + 14 + 18 * k as i32),
            FONT,
            0.42,
            Scalar::all(210.0),
            1,
            imgproc::LINE_AA,
            false,
        )?;
    }
    Ok((canvas, drawing))
}

/// The top-left corner of cell `i` in the chain view.
fn cell_origin(i: usize) -> (i32, i32) {
    let (col, row) = ((i % COLUMNS) as i32, (i / COLUMNS) as i32);
    (
        GAP + col * (CELL + GAP),
        HEADER + row * (CELL + CAPTION + GAP),
    )
}

/// The outline of `mask` (over its own photo) carried into another photo by `h`, then onto a
/// crop of it at `origin`, scaled by `scale`.
fn carried_outline(
    mask: &Mask,
    h: &Mat3,
    origin: (f64, f64),
    scale: f64,
) -> Result<Vector<Vector<Point>>> {
    let whole = Rect::new(0, 0, mask.width as i32, mask.height as i32);
    let contours = outlines(mask, whole)?;
    Ok(contours
        .iter()
        .map(|c| {
            c.iter()
                .filter_map(|p| apply(h, f64::from(p.x), f64::from(p.y)))
                .map(|(x, y)| {
                    Point::new(
                        ((x - origin.0) * scale).round() as i32,
                        ((y - origin.1) * scale).round() as i32,
                    )
                })
                .collect()
        })
        .collect())
}

/// Two photos side by side at one height, joined by their inlier matches.
pub fn pair_view(
    a: &Mat,
    b: &Mat,
    points: &[PointPair],
    caption: &str,
    height: i32,
) -> Result<Mat> {
    let (sa, sb) = (
        f64::from(height) / a.rows() as f64,
        f64::from(height) / b.rows() as f64,
    );
    let (ra, rb) = (resized(a, sa)?, resized(b, sb)?);
    let width = ra.cols() + GAP + rb.cols();
    let mut canvas = Mat::new_rows_cols_with_default(
        height + HEADER,
        width,
        CV_8UC3,
        Scalar::new(40.0, 36.0, 32.0, 0.0),
    )?;
    ra.copy_to(&mut Mat::roi_mut(
        &mut canvas,
        Rect::new(0, HEADER, ra.cols(), ra.rows()),
    )?)?;
    let bx = ra.cols() + GAP;
    rb.copy_to(&mut Mat::roi_mut(
        &mut canvas,
        Rect::new(bx, HEADER, rb.cols(), rb.rows()),
    )?)?;
    for (k, p) in points.iter().enumerate() {
        let colour = palette(k);
        let pa = Point::new(
            (f64::from(p[0]) * sa).round() as i32,
            (f64::from(p[1]) * sa).round() as i32 + HEADER,
        );
        let pb = Point::new(
            (f64::from(p[2]) * sb).round() as i32 + bx,
            (f64::from(p[3]) * sb).round() as i32 + HEADER,
        );
        match_line(&mut canvas, pa, pb, colour)?;
    }
    heading_line(&mut canvas, caption)?;
    Ok(canvas)
}

/// Shrinks a finished picture to `width` if it is wider (chain and pair views).
pub fn fit_width(picture: Mat, width: Option<u32>) -> Result<Mat> {
    match width {
        Some(w) if (w as i32) < picture.cols() => {
            resized(&picture, f64::from(w) / picture.cols() as f64)
        }
        _ => Ok(picture),
    }
}

pub fn encode(picture: &Mat, encoding: Encoding) -> Result<Vec<u8>> {
    let mut out = Vector::<u8>::new();
    let params: Vector<i32> = match encoding {
        Encoding::Png => Vector::from_slice(&[imgcodecs::IMWRITE_PNG_COMPRESSION, 3]),
        Encoding::Jpeg => Vector::from_slice(&[imgcodecs::IMWRITE_JPEG_QUALITY, 88]),
    };
    imgcodecs::imencode(
        &format!(".{}", encoding.extension()),
        picture,
        &mut out,
        &params,
    )?;
    Ok(out.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grey(w: i32, h: i32) -> Mat {
        Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(128.0)).unwrap()
    }

    fn square(w: u32, h: u32, x0: u32, y0: u32, side: u32) -> Mask {
        let mut m = Mask::new(w, h).unwrap();
        for y in y0..y0 + side {
            for x in x0..x0 + side {
                m.set(x, y);
            }
        }
        m
    }

    fn pixel(m: &Mat, x: i32, y: i32) -> [u8; 3] {
        let v = m.at_2d::<core::Vec3b>(y, x).unwrap();
        [v[0], v[1], v[2]]
    }

    #[test]
    fn numbers_and_legend_never_cover_a_detection() {
        // A dozen cracks on a 512×512 photo: diagonal and horizontal lines close together.
        let photo = Mat::new_rows_cols_with_default(512, 512, CV_8UC3, Scalar::all(128.0)).unwrap();
        let mut drawn = Vec::new();
        for k in 0..12u32 {
            let mut mask = Mask::new(512, 512).unwrap();
            for t in 0..200u32 {
                let (x, y) = if k % 2 == 0 {
                    (20 + t, 30 + k * 38 + t / 4)
                } else {
                    (300 + t / 2, 10 + k * 36 + t / 8)
                };
                for w in 0..3 {
                    mask.set(x.min(511), (y + w).min(511));
                }
            }
            drawn.push(Drawn {
                class: "crack".into(),
                mask,
                label: format!("crack 0.9{k} L 200 px"),
            });
        }
        let plain = shapes_on(&photo, &drawn, 1.0).unwrap();
        let out = overlay(&photo, &drawn, None).unwrap();
        assert_eq!(out.cols(), 512);
        assert!(out.rows() > 512, "a legend strip is added below the photo");
        let (mut covered, mut on) = (0, 0);
        for d in &drawn {
            for y in 0..512 {
                for x in 0..512 {
                    if d.mask.get(x, y) {
                        on += 1;
                        let (a, b) = (
                            plain.at_2d::<core::Vec3b>(y as i32, x as i32).unwrap(),
                            out.at_2d::<core::Vec3b>(y as i32, x as i32).unwrap(),
                        );
                        covered += usize::from(a != b);
                    }
                }
            }
        }
        assert!(on > 5000);
        assert_eq!(
            covered, 0,
            "a number or label covers {covered} of {on} crack pixels"
        );
        // Every number is drawn: the photo differs from the shapes alone away from the cracks.
        let differs = (0..512)
            .flat_map(|y| (0..512).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                plain.at_2d::<core::Vec3b>(y, x).unwrap() != out.at_2d::<core::Vec3b>(y, x).unwrap()
            })
            .count();
        assert!(differs > 12 * 50, "only {differs} pixels of numbers");
    }

    #[test]
    fn overlay_draws_the_detection_where_it_is_and_nowhere_else() {
        let photo = grey(400, 300);
        let d = Drawn {
            class: "crack".into(),
            mask: square(400, 300, 100, 100, 80),
            label: "crack".into(),
        };
        let out = overlay(&photo, &[d], Some(200)).unwrap();
        // The photo's 200×150, then the legend strip.
        assert_eq!(out.cols(), 200);
        assert!(out.rows() > 150);
        // Inside the (halved) square: tinted red. Far away: the photo's grey.
        let inside = pixel(&out, 70, 70);
        assert!(inside[2] > inside[0] + 40, "{inside:?}");
        assert_eq!(pixel(&out, 190, 140), [128, 128, 128]);
        assert_eq!(
            pixel(&out, 190, out.rows() - 2),
            [250, 250, 250],
            "the legend's ground"
        );
        // The outline, at the square's left edge.
        let edge = pixel(&out, 50, 75);
        assert!(edge[2] > 200 && edge[0] < 100, "{edge:?}");
    }

    fn cells(n: usize) -> Vec<Cell> {
        (0..n)
            .map(|_| {
                let photo = grey(600, 400);
                let mask = square(600, 400, 250, 150, 100);
                let window = crop_window(&mask, 600, 400);
                Cell {
                    crop: Mat::roi(&photo, window).unwrap().try_clone().unwrap(),
                    window,
                    mask,
                    class: "crack".into(),
                    caption: vec!["2024-05-01".into(), "a.jpg".into()],
                    earlier: None,
                }
            })
            .collect()
    }

    #[test]
    fn a_thumbnail_fits_its_square_and_outlines_the_defect() {
        let cell = cells(1).remove(0);
        let t = thumbnail(&cell, 120).unwrap();
        assert_eq!((t.cols(), t.rows()), (120, 120));
        // The square's left edge (photo x 250) is outlined in the crack colour.
        let scale = 120.0 / f64::from(cell.window.width);
        let x = ((250 - cell.window.x) as f64 * scale).round() as i32;
        let edge = (x - 1..=x + 1)
            .map(|x| pixel(&t, x, 60))
            .max_by_key(|p| p[2])
            .unwrap();
        assert!(edge[2] > 180 && edge[0] < 120, "{edge:?}");
        assert_eq!(pixel(&t, 2, 2), [128, 128, 128]);
    }

    #[test]
    fn chain_view_lays_out_cells_and_draws_the_match_lines() {
        let link = Link {
            a: 0,
            b: 1,
            points: vec![[300.0, 200.0, 300.0, 200.0]],
            votes: 1,
        };
        let (out, drawing) = chain_view("chain 1", &cells(2), &[link], 0).unwrap();
        assert_eq!(drawing, Drawing { links: 1, lines: 1 });
        assert_eq!(out.cols(), 2 * CELL + 3 * GAP);
        assert_eq!(out.rows(), HEADER + CELL + CAPTION + 2 * GAP + FOOTER);
        // The line between the two crops' centres crosses the gap between the cells.
        let gap_x = GAP + CELL + GAP / 2;
        let y = HEADER + CELL / 2;
        let px = pixel(&out, gap_x, y);
        assert_ne!(px, [32, 36, 40], "no match line across the gap");
        let png = encode(&out, Encoding::Png).unwrap();
        assert_eq!(&png[..4], b"\x89PNG");
    }

    #[test]
    fn a_chain_of_twelve_draws_a_spanning_tree_between_neighbours_only() {
        // Every occurrence matched with every other, 60 voting matches each.
        let n = 12;
        let mut links = Vec::new();
        for a in 0..n {
            for b in a + 1..n {
                links.push(Link {
                    a,
                    b,
                    points: (0..60)
                        .map(|k| [260.0 + k as f32, 200.0, 260.0 + k as f32, 200.0])
                        .collect(),
                    votes: (60 + a + b) as i64,
                });
            }
        }
        let drawn = drawn_links(n, &links);
        // A tree over the 12 cells (3 rows of 4, connected through neighbours): 11 links, each
        // between cells side by side or one above the other.
        assert_eq!(drawn.len(), n - 1);
        for &k in &drawn {
            let (a, b) = (links[k].a, links[k].b);
            assert!(neighbours(a, b), "{a}-{b} are not neighbours");
        }
        let mut joined = Joined::new(n);
        for &k in &drawn {
            assert!(
                joined.join(links[k].a, links[k].b),
                "a cycle in the drawn links"
            );
        }
        let (_, drawing) = chain_view("chain 2", &cells(n), &links, 0).unwrap();
        assert_eq!(drawing.links, n - 1);
        assert!(
            drawing.lines <= (n - 1) * LINES_PER_LINK,
            "{} lines for {} links",
            drawing.lines,
            drawing.links
        );
        assert!(drawing.lines >= n - 1, "{drawing:?}");
        // Links between cells apart are left out even when no neighbour link joins them: two
        // cells in different rows and columns.
        let far = [Link {
            a: 0,
            b: 5,
            points: vec![[300.0, 200.0, 300.0, 200.0]],
            votes: 9,
        }];
        assert!(drawn_links(6, &far).is_empty());
    }

    #[test]
    fn the_earlier_outline_is_drawn_where_the_homography_carries_it() {
        let mut two = cells(2);
        // The earlier occurrence: a square at x 230 in its own photo, carried 20 px left by the
        // homography, to x 210 in the later photo, partly beside the later square (x 250).
        two[0].mask = square(600, 400, 230, 150, 100);
        two[0].window = crop_window(&two[0].mask, 600, 400);
        let shift = [[1.0, 0.0, -20.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let (plain, _) = chain_view("c", &two, &[], 0).unwrap();
        two[1].earlier = Some((0, shift));
        let (out, _) = chain_view("c", &two, &[], 0).unwrap();
        let differs = |x0: i32, y0: i32, w: i32, h: i32| {
            (y0..y0 + h)
                .flat_map(|y| (x0..x0 + w).map(move |x| (x, y)))
                .filter(|&(x, y)| pixel(&plain, x, y) != pixel(&out, x, y))
                .count()
        };
        // Only the second cell changes, and there along the carried square's outline.
        assert_eq!(differs(GAP, HEADER, CELL, CELL), 0);
        assert!(differs(GAP + CELL + GAP, HEADER, CELL, CELL) > 100);
        // Its left edge, at photo x 210, is drawn white on the second crop.
        let win = two[1].window;
        let scale = f64::from(CELL) / f64::from(win.width.max(win.height));
        let x = GAP + CELL + GAP + ((210 - win.x) as f64 * scale).round() as i32;
        let y = HEADER + ((200 - win.y) as f64 * scale).round() as i32;
        let edge = (x - 1..=x + 1).map(|x| pixel(&out, x, y)).max().unwrap();
        assert!(edge.iter().all(|&c| c > 170), "{edge:?} at ({x}, {y})");
    }

    #[test]
    fn pair_view_is_the_requested_height_with_both_photos() {
        let (a, b) = (grey(400, 300), grey(300, 300));
        let out = pair_view(&a, &b, &[[10.0, 10.0, 20.0, 20.0]], "pair", 150).unwrap();
        assert_eq!(out.rows(), 150 + HEADER);
        assert_eq!(out.cols(), 200 + GAP + 150);
        let jpg = encode(&fit_width(out, Some(100)).unwrap(), Encoding::Jpeg).unwrap();
        let back = image::load_from_memory(&jpg).unwrap();
        assert_eq!(back.width(), 100);
    }
}

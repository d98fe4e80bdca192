//! A chain's occurrences side by side, each cropped around its defect, with the keypoint
//! matches that joined them (the paper's Fig. 1).

use super::*;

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

pub(crate) const CELL: i32 = 360;

pub(crate) const CAPTION: i32 = 46;

pub(crate) const GAP: i32 = 8;

pub(crate) const HEADER: i32 = 34;

pub(crate) const FOOTER: i32 = 44;

pub(crate) const COLUMNS: usize = 4;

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
pub(crate) fn neighbours(a: usize, b: usize) -> bool {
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
pub(crate) fn cell_origin(i: usize) -> (i32, i32) {
    let (col, row) = ((i % COLUMNS) as i32, (i / COLUMNS) as i32);
    (
        GAP + col * (CELL + GAP),
        HEADER + row * (CELL + CAPTION + GAP),
    )
}

/// The outline of `mask` (over its own photo) carried into another photo by `h`, then onto a
/// crop of it at `origin`, scaled by `scale`.
pub(crate) fn carried_outline(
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

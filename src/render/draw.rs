//! Drawing primitives shared by every picture: mask outlines placed on a canvas, filled
//! shapes, headings, match lines and text labels.

use super::*;

/// The outlines of a mask, in photo pixels, limited to `window` (a photo-pixel rectangle).
pub(crate) fn outlines(mask: &Mask, window: Rect) -> Result<Vector<Vector<Point>>> {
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
pub(crate) fn placed(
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
pub(crate) fn draw_shapes(
    canvas: &mut Mat,
    shapes: &[(Vector<Vector<Point>>, Scalar)],
) -> Result<()> {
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

pub(crate) const FONT: i32 = imgproc::FONT_HERSHEY_SIMPLEX;

/// The white line of text across the top band of a view.
pub(crate) fn heading_line(canvas: &mut Mat, text: &str) -> Result<()> {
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
pub(crate) fn match_line(canvas: &mut Mat, a: Point, b: Point, colour: Scalar) -> Result<()> {
    imgproc::line(canvas, a, b, colour, 1, imgproc::LINE_AA, 0)?;
    for q in [a, b] {
        imgproc::circle(canvas, q, 3, colour, imgproc::FILLED, imgproc::LINE_AA, 0)?;
    }
    Ok(())
}

/// A text label on a filled box; `at` is the top-left corner. Returns the box height.
pub(crate) fn label(
    canvas: &mut Mat,
    text: &str,
    at: (i32, i32),
    colour: Scalar,
    size: f64,
) -> Result<i32> {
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

pub(crate) fn tag_size(text: &str, size: f64) -> Result<(i32, i32)> {
    let mut baseline = 0;
    let t = imgproc::get_text_size(text, FONT, size, 1, &mut baseline)?;
    Ok((t.width + 6, t.height + baseline + 6))
}

/// A number on a filled box with a thin dark border, top-left at `at`.
pub(crate) fn tag(
    canvas: &mut Mat,
    text: &str,
    at: (i32, i32),
    colour: Scalar,
    size: f64,
) -> Result<()> {
    let (w, h) = tag_size(text, size)?;
    label(canvas, text, at, colour, size)?;
    let rect = Rect::new(at.0, at.1, w, h);
    imgproc::rectangle(canvas, rect, Scalar::all(20.0), 1, imgproc::LINE_8, 0)?;
    Ok(())
}

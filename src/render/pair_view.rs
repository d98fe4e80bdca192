//! A verified photo pair side by side with its inliers.

use super::*;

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

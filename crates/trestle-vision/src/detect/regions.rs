//! From masks to detections: connected regions, fragments joined into one detection, their
//! boxes and outlines.

use super::*;

/// Every 8-connected region of `binary` with at least `min_area` pixels, measured.
pub fn regions(
    binary: &[u8],
    width: u32,
    height: u32,
    probability: &[f32],
    class: &str,
    min_area: u64,
) -> Result<Vec<Found>, DetectError> {
    let image = mask_mat(binary, width as usize, height as usize)?;
    let mut labels = Mat::default();
    let mut stats = Mat::default();
    let mut centroids = Mat::default();
    let n = imgproc::connected_components_with_stats(
        &image,
        &mut labels,
        &mut stats,
        &mut centroids,
        8,
        CV_32S,
    )?;
    drop(image);
    let labels: &[i32] = labels.data_typed()?;
    let mut out = Vec::new();
    for id in 1..n {
        let stat = |k: i32| -> Result<i32, opencv::Error> { Ok(*stats.at_2d::<i32>(id, k)?) };
        let area = stat(imgproc::CC_STAT_AREA)? as u64;
        if area < min_area {
            continue;
        }
        let (x0, y0) = (
            stat(imgproc::CC_STAT_LEFT)? as u32,
            stat(imgproc::CC_STAT_TOP)? as u32,
        );
        let (cw, ch) = (
            stat(imgproc::CC_STAT_WIDTH)? as u32,
            stat(imgproc::CC_STAT_HEIGHT)? as u32,
        );
        let mut crop = vec![0u8; (cw * ch) as usize];
        let mut sum = 0f64;
        for y in 0..ch {
            for x in 0..cw {
                let at = ((y0 + y) * width + x0 + x) as usize;
                if labels[at] == id {
                    crop[(y * cw + x) as usize] = 1;
                    sum += f64::from(probability[at]);
                }
            }
        }
        out.push(measure(
            &crop,
            [x0, y0, cw, ch],
            (width, height),
            class,
            sum / area as f64,
            area,
        )?);
    }
    Ok(out)
}

/// Fragments that continue or run into each other ([`joining::groups`]) merged into one
/// detection each: the union of their masks, measured anew, scored by the area-weighted mean.
pub fn join(
    fragments: Vec<Found>,
    gap: f64,
    branch_gap: Option<f64>,
    size: (u32, u32),
) -> Result<Vec<Found>, DetectError> {
    if fragments.len() < 2 {
        return Ok(fragments);
    }
    let seen: Vec<joining::Fragment> = fragments
        .iter()
        .map(|f| {
            let [x0, y0, w, h] = f.bbox;
            let (skeleton, pw, ph) = skeleton(&f.crop, w, h);
            // The padded skeleton starts one pixel up and left of the box.
            let origin = (f64::from(x0) - 1.0, f64::from(y0) - 1.0);
            let pixels = skeleton
                .iter()
                .enumerate()
                .filter(|(_, &v)| v != 0)
                .map(|(i, _)| (origin.0 + (i % pw) as f64, origin.1 + (i / pw) as f64))
                .collect();
            joining::Fragment::new(joining::ends(&skeleton, pw, ph, origin), pixels)
        })
        .collect();
    let group = joining::groups(&seen, gap, branch_gap);
    let count = group.iter().max().map_or(0, |g| g + 1);
    let mut members: Vec<Vec<Found>> = (0..count).map(|_| Vec::new()).collect();
    for (f, g) in fragments.into_iter().zip(group) {
        members[g].push(f);
    }
    let mut out = Vec::with_capacity(count);
    for mut parts in members {
        if parts.len() == 1 {
            out.extend(parts.pop());
            continue;
        }
        let x0 = parts.iter().map(|f| f.bbox[0]).min().unwrap_or(0);
        let y0 = parts.iter().map(|f| f.bbox[1]).min().unwrap_or(0);
        let x1 = parts
            .iter()
            .map(|f| f.bbox[0] + f.bbox[2])
            .max()
            .unwrap_or(0);
        let y1 = parts
            .iter()
            .map(|f| f.bbox[1] + f.bbox[3])
            .max()
            .unwrap_or(0);
        let (cw, ch) = (x1 - x0, y1 - y0);
        let mut crop = vec![0u8; (cw * ch) as usize];
        let (mut area, mut weighted) = (0u64, 0f64);
        for f in &parts {
            let [fx, fy, fw, fh] = f.bbox;
            for y in 0..fh {
                for x in 0..fw {
                    if f.crop[(y * fw + x) as usize] != 0 {
                        crop[((fy - y0 + y) * cw + fx - x0 + x) as usize] = 1;
                    }
                }
            }
            area += f.area;
            weighted += f.score * f.area as f64;
        }
        let class = parts[0].class.clone();
        out.push(measure(
            &crop,
            [x0, y0, cw, ch],
            size,
            &class,
            weighted / area.max(1) as f64,
            area,
        )?);
    }
    Ok(out)
}

/// `[x, y, w, h]` of the set pixels of a crop, None when it is empty.
pub(crate) fn tight_box(crop: &[u8], w: u32, h: u32) -> Option<[u32; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for y in 0..h {
        for x in 0..w {
            if crop[(y * w + x) as usize] != 0 {
                (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
            }
        }
    }
    (x0 != u32::MAX).then(|| [x0, y0, x1 - x0 + 1, y1 - y0 + 1])
}

/// A row-major 8-bit buffer as an OpenCV matrix of `height` rows.
pub(crate) fn mask_mat(data: &[u8], width: usize, height: usize) -> Result<Mat, DetectError> {
    let mut mat = Mat::new_rows_cols_with_default(
        height as i32,
        width as i32,
        CV_8U,
        opencv::core::Scalar::all(0.0),
    )?;
    mat.data_bytes_mut()?.copy_from_slice(data);
    Ok(mat)
}

/// Outer contours of a crop, simplified (Douglas-Peucker, 1 px), in photo pixels.
pub(crate) fn outline(
    crop: &[u8],
    w: u32,
    h: u32,
    x0: u32,
    y0: u32,
) -> Result<Vec<Vec<f64>>, DetectError> {
    let mat = mask_mat(crop, w as usize, h as usize)?;
    let mut contours: Vector<Vector<Point>> = Vector::new();
    imgproc::find_contours(
        &mat,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_SIMPLE,
        Point::new(x0 as i32, y0 as i32),
    )?;
    let mut out = Vec::new();
    for contour in contours.iter() {
        let mut simple: Vector<Point> = Vector::new();
        imgproc::approx_poly_dp(&contour, &mut simple, 1.0, true)?;
        // A COCO polygon needs three points; a 1-2 px blob keeps its raw contour or is boxed.
        let points: Vec<Point> = if simple.len() >= 3 {
            simple.to_vec()
        } else if contour.len() >= 3 {
            contour.to_vec()
        } else {
            let p = contour.get(0)?;
            vec![p, Point::new(p.x + 1, p.y), Point::new(p.x + 1, p.y + 1)]
        };
        out.push(
            points
                .iter()
                .flat_map(|p| [f64::from(p.x), f64::from(p.y)])
                .collect(),
        );
    }
    Ok(out)
}

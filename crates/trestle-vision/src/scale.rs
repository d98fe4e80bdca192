//! The photo's scale from a detected ruler: millimetre tick marks along its edge, longer every
//! 5 and 10 mm. The ruler's long axis comes from its mask (principal axis); grey profiles along
//! that axis, one per line across the ruler, are autocorrelated; each line's first clear period
//! is a candidate. Lines through all ticks repeat every millimetre, lines through the longer ticks
//! only every 5 or 10. The scale is given only when two periods in the ratio 5 (1 and 5 mm) or 2
//! (5 and 10 mm) agree across several lines; otherwise it is not read (None), never guessed.

/// The photo's scale from its ruler detections (their median where several can be read);
/// `bgr` is the upright photo the detections were made on.
pub fn read(
    bgr: &opencv::core::Mat,
    rulers: &[&super::detect::Found],
) -> Result<Option<f64>, opencv::Error> {
    use opencv::prelude::*;
    if rulers.is_empty() {
        return Ok(None);
    }
    let mut grey = opencv::core::Mat::default();
    opencv::imgproc::cvt_color_def(bgr, &mut grey, opencv::imgproc::COLOR_BGR2GRAY)?;
    let (w, bytes) = (grey.cols() as usize, grey.data_bytes()?);
    let mut readings: Vec<f64> = Vec::new();
    for ruler in rulers {
        let [x0, y0, cw, ch] = ruler.bbox.map(|v| v as usize);
        let values: Vec<f32> = (y0..y0 + ch)
            .flat_map(|y| (x0..x0 + cw).map(move |x| (x, y)))
            .map(|(x, y)| f32::from(bytes[y * w + x]) / 255.0)
            .collect();
        let crop = RulerCrop {
            width: cw,
            height: ch,
            mask: &ruler.crop,
            grey: &values,
        };
        readings.extend(mm_per_px(&crop));
    }
    readings.sort_by(f64::total_cmp);
    Ok(readings.get(readings.len() / 2).copied())
}

/// A ruler's pixels: the crop of its mask and of the photo's grey values under it.
pub struct RulerCrop<'a> {
    pub width: usize,
    pub height: usize,
    pub mask: &'a [u8],
    pub grey: &'a [f32],
}

/// Millimetres per pixel, if the ticks can be read.
pub fn mm_per_px(ruler: &RulerCrop) -> Option<f64> {
    let axis = principal_axis(ruler)?;
    let periods = line_periods(ruler, &axis);
    scale_from_periods(&periods, axis.across)
}

/// Lines sampled across a ruler, and the longest period looked for (profile samples of 0.5 px:
/// 10 mm at up to 15 px per mm).
const MAX_LINES: usize = 48;
const MAX_LAG: usize = 300;

struct Axis {
    cx: f64,
    cy: f64,
    /// Unit vectors along and across the ruler.
    u: (f64, f64),
    v: (f64, f64),
    along: (f64, f64),
    across: (f64, f64),
}

fn principal_axis(r: &RulerCrop) -> Option<Axis> {
    let mut n = 0f64;
    let (mut sx, mut sy) = (0f64, 0f64);
    for y in 0..r.height {
        for x in 0..r.width {
            if r.mask[y * r.width + x] != 0 {
                n += 1.0;
                sx += x as f64;
                sy += y as f64;
            }
        }
    }
    if n < 100.0 {
        return None;
    }
    let (cx, cy) = (sx / n, sy / n);
    let (mut cxx, mut cyy, mut cxy) = (0f64, 0f64, 0f64);
    for y in 0..r.height {
        for x in 0..r.width {
            if r.mask[y * r.width + x] != 0 {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                cxx += dx * dx;
                cyy += dy * dy;
                cxy += dx * dy;
            }
        }
    }
    let angle = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
    let u = (angle.cos(), angle.sin());
    let v = (-u.1, u.0);
    let (mut a0, mut a1, mut b0, mut b1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for y in 0..r.height {
        for x in 0..r.width {
            if r.mask[y * r.width + x] != 0 {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let (a, b) = (dx * u.0 + dy * u.1, dx * v.0 + dy * v.1);
                (a0, a1, b0, b1) = (a0.min(a), a1.max(a), b0.min(b), b1.max(b));
            }
        }
    }
    // A ruler is long and thin.
    if (a1 - a0) < 4.0 * (b1 - b0) {
        return None;
    }
    Some(Axis {
        cx,
        cy,
        u,
        v,
        along: (a0, a1),
        across: (b0, b1),
    })
}

fn sample(r: &RulerCrop, x: f64, y: f64) -> Option<f32> {
    if x < 0.0 || y < 0.0 {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    if x0 + 1 >= r.width || y0 + 1 >= r.height {
        return None;
    }
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let at = |xx: usize, yy: usize| r.grey[yy * r.width + xx];
    Some(
        at(x0, y0) * (1.0 - fx) * (1.0 - fy)
            + at(x0 + 1, y0) * fx * (1.0 - fy)
            + at(x0, y0 + 1) * (1.0 - fx) * fy
            + at(x0 + 1, y0 + 1) * fx * fy,
    )
}

/// Each line across the ruler whose grey profile repeats: where it crosses (`b`, pixels from
/// the axis) and its first clear period (pixels).
fn line_periods(r: &RulerCrop, axis: &Axis) -> Vec<(f64, f64)> {
    let step = 0.5;
    let (a0, a1) = (axis.along.0 + 2.0, axis.along.1 - 2.0);
    let (b0, b1) = axis.across;
    let mut out = Vec::new();
    // At most MAX_LINES lines, evenly across: enough for the 1-5-10 pattern, bounded work.
    let spacing = ((b1 - b0 - 2.0) / MAX_LINES as f64).max(1.0);
    let mut b = b0 + 1.0;
    while b <= b1 - 1.0 {
        let mut profile = Vec::new();
        let mut a = a0;
        while a <= a1 {
            let (x, y) = (
                axis.cx + a * axis.u.0 + b * axis.v.0,
                axis.cy + a * axis.u.1 + b * axis.v.1,
            );
            match sample(r, x, y) {
                Some(g) => profile.push(f64::from(g)),
                None => profile.push(f64::NAN),
            }
            a += step;
        }
        if let Some(p) = first_period(&profile) {
            out.push((b, p * step));
        }
        b += spacing;
    }
    out
}

/// The lag of the first autocorrelation peak above 0.4 (profile samples), if any.
fn first_period(profile: &[f64]) -> Option<f64> {
    let valid: Vec<f64> = profile.iter().copied().filter(|v| v.is_finite()).collect();
    if valid.len() < 40 {
        return None;
    }
    let mean = valid.iter().sum::<f64>() / valid.len() as f64;
    let centred: Vec<f64> = profile
        .iter()
        .map(|v| if v.is_finite() { v - mean } else { 0.0 })
        .collect();
    let energy: f64 = centred.iter().map(|v| v * v).sum();
    if energy < 1e-6 * centred.len() as f64 {
        return None;
    }
    let max_lag = (centred.len() / 4).min(MAX_LAG);
    let r: Vec<f64> = (0..=max_lag)
        .map(|lag| {
            centred
                .iter()
                .zip(&centred[lag..])
                .map(|(a, b)| a * b)
                .sum::<f64>()
                / energy
        })
        .collect();
    // Past the central lobe: the first local maximum that is clearly periodic.
    let start = (1..r.len()).find(|&i| r[i] < 0.0)?;
    (start + 1..r.len().saturating_sub(1))
        .find(|&i| r[i] > 0.4 && r[i] >= r[i - 1] && r[i] >= r[i + 1])
        .map(|i| {
            // Parabolic refinement of the peak.
            let (a, b, c) = (r[i - 1], r[i], r[i + 1]);
            let d = a - 2.0 * b + c;
            i as f64
                + if d.abs() > 1e-12 {
                    0.5 * (a - c) / d
                } else {
                    0.0
                }
        })
}

/// Clusters the line periods and reads the millimetre from the 1-5-10 pattern. Ticks grow from
/// one edge, so lines that repeat every millimetre lie nearer that edge than those repeating
/// every 5 mm, and those nearer than the 10 mm ones: a reading must keep that order.
fn scale_from_periods(lines: &[(f64, f64)], (b0, b1): (f64, f64)) -> Option<f64> {
    let mut sorted: Vec<(f64, f64)> = lines.iter().copied().filter(|l| l.1 >= 3.0).collect();
    sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
    // Clusters of periods within 6 % of their first member, kept when 3 lines agree.
    let mut clusters: Vec<Vec<(f64, f64)>> = Vec::new();
    for line in sorted {
        match clusters.last_mut() {
            Some(c) if line.1 <= c[0].1 * 1.06 => c.push(line),
            _ => clusters.push(vec![line]),
        }
    }
    // (period, mean distance of its lines from each edge)
    let centres: Vec<(f64, f64, f64)> = clusters
        .iter()
        .filter(|c| c.len() >= 3)
        .map(|c| {
            let mut periods: Vec<f64> = c.iter().map(|l| l.1).collect();
            periods.sort_by(f64::total_cmp);
            let b = c.iter().map(|l| l.0).sum::<f64>() / c.len() as f64;
            (periods[periods.len() / 2], b - b0, b1 - b)
        })
        .collect();
    let near = |target: f64| {
        centres
            .iter()
            .find(|c| (c.0 / target - 1.0).abs() < 0.06)
            .copied()
    };
    let ordered = |steps: &[(f64, f64, f64)]| {
        let from_first = steps.windows(2).all(|w| w[0].1 < w[1].1);
        let from_second = steps.windows(2).all(|w| w[0].2 < w[1].2);
        from_first || from_second
    };
    // Millimetre ticks resolved: periods of 1, 5 and 10 mm, in order from the edge.
    for &mm in &centres {
        if let (Some(five), Some(ten)) = (near(5.0 * mm.0), near(10.0 * mm.0)) {
            if ordered(&[mm, five, ten]) {
                return Some(1.0 / mm.0);
            }
        }
    }
    // Millimetres blurred away: 5 and 10 mm, nothing finer repeating, in order.
    if let Some(&five) = centres.first().filter(|c| c.0 >= 8.0) {
        if let Some(ten) = near(2.0 * five.0) {
            if ordered(&[five, ten]) {
                return Some(5.0 / five.0);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A horizontal ruler, light body, dark ticks every `px` pixels from its top edge: 1 mm
    /// ticks 20 % of its height, 5 mm ones 32 %, 10 mm ones 45 %.
    fn ruler(px: f64, length_mm: usize, height: usize) -> (usize, usize, Vec<u8>, Vec<f32>) {
        let w = (length_mm as f64 * px) as usize + 12;
        let h = height + 8;
        let mut mask = vec![0u8; w * h];
        let mut grey = vec![0.4f32; w * h];
        for y in 4..4 + height {
            for x in 4..w - 4 {
                mask[y * w + x] = 1;
                grey[y * w + x] = 0.9;
            }
        }
        for mm in 0..=length_mm {
            let x = 6.0 + mm as f64 * px;
            let len = height as f64
                * if mm % 10 == 0 {
                    0.45
                } else if mm % 5 == 0 {
                    0.32
                } else {
                    0.2
                };
            for y in 4..4 + len as usize {
                for xx in
                    x.floor() as usize..=(x.floor() as usize + (px / 4.0).max(1.0) as usize - 1)
                {
                    if xx < w {
                        grey[y * w + xx] = 0.1;
                    }
                }
            }
        }
        (w, h, mask, grey)
    }

    #[test]
    fn reads_the_scale_of_a_millimetre_ruler() {
        for px in [4.0, 5.5] {
            let (w, h, mask, grey) = ruler(px, 150, 50);
            let crop = RulerCrop {
                width: w,
                height: h,
                mask: &mask,
                grey: &grey,
            };
            let s = mm_per_px(&crop).expect("a readable ruler");
            assert!((s - 1.0 / px).abs() / (1.0 / px) < 0.03, "{px}: {s}");
        }
    }

    #[test]
    fn a_blob_or_a_blank_bar_gives_no_scale() {
        let (w, h) = (300, 40);
        let mask = vec![1u8; w * h];
        let grey = vec![0.8f32; w * h];
        let crop = RulerCrop {
            width: w,
            height: h,
            mask: &mask,
            grey: &grey,
        };
        assert_eq!(mm_per_px(&crop), None);
        let square = RulerCrop {
            width: 60,
            height: 60,
            mask: &[1u8; 3600],
            grey: &[0.5f32; 3600],
        };
        assert_eq!(mm_per_px(&square), None);
    }
}

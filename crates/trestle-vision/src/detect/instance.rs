//! Instance segmentation (models.toml task `instance`, Mask R-CNN's outputs): one detection per
//! instance above its class's threshold.

use super::*;

impl Segmenter {
    /// An instance model on the whole photo, scaled down to `tile` on its long side; each
    /// instance over its class threshold is one detection, its mask scaled back up.
    pub fn detect_instances(&self, bgr: &Mat) -> Result<Vec<Found>, DetectError> {
        let (width, height) = (bgr.cols() as u32, bgr.rows() as u32);
        let scale = (f64::from(self.tile) / f64::from(width.max(height))).min(1.0);
        let (sw, sh) = (
            ((f64::from(width) * scale).round() as u32).max(1),
            ((f64::from(height) * scale).round() as u32).max(1),
        );
        let mut small = Mat::default();
        imgproc::resize(
            bgr,
            &mut small,
            opencv::core::Size::new(sw as i32, sh as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        let small = if small.is_continuous() {
            small
        } else {
            small.try_clone()?
        };
        let bytes = small.data_bytes()?;
        let (w, h) = (sw as usize, sh as usize);
        let mut input = vec![0f32; 3 * w * h];
        for p in 0..w * h {
            for c in 0..3 {
                let v = f32::from(bytes[p * 3 + 2 - c]) / 255.0;
                input[c * w * h + p] = (v - self.mean[c]) / self.std[c];
            }
        }
        let tensor = Tensor::from_array(([3usize, h, w], input))?;
        let mut session = self.sessions.get();
        let outputs = session.run(ort::inputs![tensor])?;
        let shape_error = |i: usize, dims: Vec<i64>| {
            DetectError::Manifest(format!(
                "{}: output {i} has shape {dims:?}, not the Mask R-CNN convention",
                self.name
            ))
        };
        let (_, boxes) = outputs[0].try_extract_tensor::<f32>()?;
        let (_, labels) = outputs[1].try_extract_tensor::<i64>()?;
        let (_, scores) = outputs[2].try_extract_tensor::<f32>()?;
        let (mask_shape, masks) = outputs[3].try_extract_tensor::<f32>()?;
        let n = scores.len();
        let dims: Vec<i64> = mask_shape.iter().copied().collect();
        if labels.len() != n || boxes.len() != 4 * n || dims != [n as i64, 1, h as i64, w as i64] {
            return Err(shape_error(3, dims));
        }
        let mut found = Vec::new();
        for i in 0..n {
            let Some(class) = usize::try_from(labels[i])
                .ok()
                .and_then(|l| self.reported.iter().find(|r| r.index == l))
            else {
                continue;
            };
            if scores[i] < class.threshold {
                continue;
            }
            let mask = &masks[i * w * h..(i + 1) * w * h];
            // The full-resolution crop under the instance's mask, by nearest sampling.
            let on = |x: u32, y: u32| {
                let sx = ((f64::from(x) + 0.5) * scale) as usize;
                let sy = ((f64::from(y) + 0.5) * scale) as usize;
                mask[sy.min(h - 1) * w + sx.min(w - 1)] >= 0.5
            };
            let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
            for sy in 0..h {
                for sx in 0..w {
                    if mask[sy * w + sx] >= 0.5 {
                        x0 = x0.min(((sx as f64) / scale).floor() as u32);
                        y0 = y0.min(((sy as f64) / scale).floor() as u32);
                        x1 = x1.max((((sx + 1) as f64) / scale).ceil() as u32);
                        y1 = y1.max((((sy + 1) as f64) / scale).ceil() as u32);
                    }
                }
            }
            if x0 == u32::MAX {
                continue;
            }
            let (x1, y1) = (x1.min(width), y1.min(height));
            let (cw, ch) = (x1 - x0, y1 - y0);
            let mut crop = vec![0u8; (cw * ch) as usize];
            for y in 0..ch {
                for x in 0..cw {
                    crop[(y * cw + x) as usize] = u8::from(on(x0 + x, y0 + y));
                }
            }
            let Some(bbox) = tight_box(&crop, cw, ch) else {
                continue;
            };
            let [bx, by, bw, bh] = bbox;
            let tight: Vec<u8> = (by..by + bh)
                .flat_map(|y| (bx..bx + bw).map(move |x| (x, y)))
                .map(|(x, y)| crop[(y * cw + x) as usize])
                .collect();
            let area = tight.iter().map(|&v| u64::from(v)).sum::<u64>();
            if area < self.min_area {
                continue;
            }
            found.push(measure(
                &tight,
                [x0 + bx, y0 + by, bw, bh],
                (width, height),
                &class.class,
                f64::from(scores[i]),
                area,
            )?);
        }
        Ok(found)
    }
}

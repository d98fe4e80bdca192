//! Crack labels of the real data sets, and detections turned back into a label's shape: what
//! the detection benches compare.

use std::path::Path;

/// The crack pixels of a label file, by the set's rule.
pub fn read_label(path: &Path, rule: &str) -> anyhow::Result<(u32, u32, Vec<u8>)> {
    let img = image::open(path)?;
    let (w, h) = (img.width(), img.height());
    let mask = match rule {
        "red==255" => img
            .to_rgba8()
            .pixels()
            .map(|p| u8::from(p[0] == 255))
            .collect(),
        "luma>=128" => img
            .to_luma8()
            .pixels()
            .map(|p| u8::from(p[0] >= 128))
            .collect(),
        other => anyhow::bail!("unknown crack rule {other:?}"),
    };
    Ok((w, h, mask))
}

/// The union of detections' masks over a `w`×`h` photo, 0/1.
pub fn union_of<'a>(
    found: impl IntoIterator<Item = &'a trestle_vision::detect::Found>,
    w: u32,
    h: u32,
) -> Vec<u8> {
    let mut out = vec![0u8; (w * h) as usize];
    for f in found {
        let [x0, y0, fw, fh] = f.bbox;
        for y in 0..fh {
            for x in 0..fw {
                if f.crop[(y * fw + x) as usize] != 0 {
                    out[((y0 + y) * w + x0 + x) as usize] = 1;
                }
            }
        }
    }
    out
}

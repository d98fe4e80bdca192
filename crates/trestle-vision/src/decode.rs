//! Image type sniffing, header checks before decoding, bounded decoding and thumbnails.

use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use image::{DynamicImage, ImageDecoder, ImageReader, Limits};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Jpeg,
    Png,
    Tiff,
}

#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("not a JPEG, PNG or TIFF image")]
    Unsupported,
    #[error("the image is {width}x{height} = {pixels} pixels, over the limit of {limit}")]
    TooLarge {
        width: u32,
        height: u32,
        pixels: u64,
        limit: u64,
    },
    #[error("the image cannot be decoded: {0}")]
    Corrupt(String),
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
}

const IMAGE_EXTENSIONS: &[&str] = &[
    "jpg", "jpeg", "jpe", "jfif", "png", "tif", "tiff", "gif", "bmp", "webp", "heic", "heif",
    "avif", "dng",
];

impl Format {
    pub fn mime(self) -> &'static str {
        match self {
            Format::Jpeg => "image/jpeg",
            Format::Png => "image/png",
            Format::Tiff => "image/tiff",
        }
    }

    fn extensions(self) -> &'static [&'static str] {
        match self {
            Format::Jpeg => &["jpg", "jpeg", "jpe", "jfif"],
            Format::Png => &["png"],
            Format::Tiff => &["tif", "tiff"],
        }
    }

    fn image_format(self) -> image::ImageFormat {
        match self {
            Format::Jpeg => image::ImageFormat::Jpeg,
            Format::Png => image::ImageFormat::Png,
            Format::Tiff => image::ImageFormat::Tiff,
        }
    }
}

/// The type from the magic bytes, whatever the file is called.
pub fn sniff(head: &[u8]) -> Option<Format> {
    if head.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(Format::Jpeg)
    } else if head.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(Format::Png)
    } else if head.starts_with(b"II*\0") || head.starts_with(b"MM\0*") {
        Some(Format::Tiff)
    } else {
        None
    }
}

pub fn sniff_file(path: &Path) -> std::io::Result<Option<Format>> {
    let mut head = Vec::with_capacity(16);
    std::fs::File::open(path)?.take(16).read_to_end(&mut head)?;
    Ok(sniff(&head))
}

/// False when the file name claims another image type than the bytes hold (a PNG named `.jpg`).
pub fn extension_agrees(file_name: &str, format: Format) -> bool {
    let Some((_, ext)) = file_name.rsplit_once('.') else {
        return true;
    };
    let ext = ext.to_ascii_lowercase();
    !IMAGE_EXTENSIONS.contains(&ext.as_str()) || format.extensions().contains(&ext.as_str())
}

fn reader(path: &Path, format: Format) -> std::io::Result<ImageReader<BufReader<std::fs::File>>> {
    let mut reader = ImageReader::new(BufReader::new(std::fs::File::open(path)?));
    reader.set_format(format.image_format());
    Ok(reader)
}

/// Width and height read from the header alone, with the pixel cap applied.
pub fn header_dimensions(
    path: &Path,
    format: Format,
    max_pixels: u64,
) -> Result<(u32, u32), DecodeError> {
    let (width, height) = reader(path, format)?
        .into_dimensions()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let pixels = u64::from(width) * u64::from(height);
    if width == 0 || height == 0 {
        return Err(DecodeError::Corrupt("the image has no pixels".into()));
    }
    if pixels > max_pixels {
        return Err(DecodeError::TooLarge {
            width,
            height,
            pixels,
            limit: max_pixels,
        });
    }
    Ok((width, height))
}

fn limits(max_pixels: u64) -> Limits {
    let mut limits = Limits::default();
    // Room for 16-bit RGBA at the pixel cap, plus decoder working memory.
    limits.max_alloc = Some(max_pixels.saturating_mul(8).saturating_add(64 << 20));
    limits
}

/// Decodes the whole image (bounded by the pixel cap) to prove that it is intact.
pub fn decode(path: &Path, format: Format, max_pixels: u64) -> Result<DynamicImage, DecodeError> {
    let (width, height) = header_dimensions(path, format, max_pixels)?;
    if format == Format::Jpeg && !jpeg_has_end_marker(path)? {
        return Err(DecodeError::Corrupt(
            "the JPEG is truncated (no end-of-image marker)".into(),
        ));
    }
    let mut reader = reader(path, format)?;
    reader.limits(limits(max_pixels));
    let mut decoder = reader
        .into_decoder()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    decoder
        .set_limits(limits(max_pixels))
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let image =
        DynamicImage::from_decoder(decoder).map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    if image.width() != width || image.height() != height {
        return Err(DecodeError::Corrupt(
            "decoded size differs from the header".into(),
        ));
    }
    Ok(image)
}

/// Lenient JPEG decoders fill a cut-off file with grey; the missing end marker gives it away.
fn jpeg_has_end_marker(path: &Path) -> std::io::Result<bool> {
    let mut file = std::fs::File::open(path)?;
    let len = file.metadata()?.len();
    let tail_len = len.min(4096);
    file.seek(SeekFrom::Start(len - tail_len))?;
    let mut tail = Vec::with_capacity(tail_len as usize);
    file.take(tail_len).read_to_end(&mut tail)?;
    // Some cameras pad after the marker; look for it among the last bytes.
    Ok(tail.windows(2).any(|w| w == [0xFF, 0xD9]))
}

/// Turns the image upright by its EXIF orientation (1..=8).
pub fn orient(image: DynamicImage, orientation: Option<u16>) -> DynamicImage {
    match orientation {
        Some(2) => image.fliph(),
        Some(3) => image.rotate180(),
        Some(4) => image.flipv(),
        Some(5) => image.rotate90().fliph(),
        Some(6) => image.rotate90(),
        Some(7) => image.rotate270().fliph(),
        Some(8) => image.rotate270(),
        _ => image,
    }
}

/// A JPEG of the upright image, its long side at most `max_side`.
pub fn thumbnail(
    image: &DynamicImage,
    orientation: Option<u16>,
    max_side: u32,
) -> Result<Vec<u8>, DecodeError> {
    let small = if image.width().max(image.height()) > max_side {
        image.thumbnail(max_side, max_side)
    } else {
        image.clone()
    };
    let small = orient(small, orientation).to_rgb8();
    let mut out = std::io::Cursor::new(Vec::new());
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 85)
        .encode_image(&small)
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 256) as u8])
        });
        let mut out = std::io::Cursor::new(Vec::new());
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode_image(&img)
            .unwrap();
        out.into_inner()
    }

    #[test]
    fn sniffs_by_content_and_checks_the_name() {
        assert_eq!(sniff(&jpeg(8, 8)), Some(Format::Jpeg));
        assert_eq!(sniff(b"\x89PNG\r\n\x1a\nrest"), Some(Format::Png));
        assert_eq!(sniff(b"II*\0"), Some(Format::Tiff));
        assert_eq!(sniff(b"hello, world"), None);
        assert!(extension_agrees("a.JPG", Format::Jpeg));
        assert!(!extension_agrees("a.jpg", Format::Png));
        assert!(extension_agrees("scan.bin", Format::Png));
        assert!(extension_agrees("noext", Format::Tiff));
    }

    #[test]
    fn decodes_intact_and_refuses_truncated() {
        let dir = tempfile::tempdir().unwrap();
        let bytes = jpeg(320, 240);
        let ok = write(dir.path(), "ok.jpg", &bytes);
        let img = decode(&ok, Format::Jpeg, 1 << 20).unwrap();
        assert_eq!((img.width(), img.height()), (320, 240));
        let cut = write(dir.path(), "cut.jpg", &bytes[..bytes.len() / 2]);
        assert!(matches!(
            decode(&cut, Format::Jpeg, 1 << 20),
            Err(DecodeError::Corrupt(_))
        ));
    }

    #[test]
    fn pixel_cap_applies_from_the_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "ok.jpg", &jpeg(320, 240));
        assert!(matches!(
            header_dimensions(&p, Format::Jpeg, 320 * 240 - 1),
            Err(DecodeError::TooLarge {
                width: 320,
                height: 240,
                ..
            })
        ));
    }

    #[test]
    fn thumbnail_is_upright_and_small() {
        let img = DynamicImage::ImageRgb8(image::RgbImage::new(400, 100));
        let jpg = thumbnail(&img, Some(6), 200).unwrap();
        let back = image::load_from_memory(&jpg).unwrap();
        assert_eq!((back.width(), back.height()), (50, 200));
    }
}

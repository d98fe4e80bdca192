//! EXIF (capture time, GPS, camera, orientation) and DJI XMP gimbal angles, read defensively:
//! an absurd value becomes "unknown", never an error.

use std::io::{BufReader, Read};
use std::path::Path;

use exif::{In, Tag, Value};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gps {
    pub lat: f64,
    pub lon: f64,
    pub alt: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gimbal {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Exif {
    /// `YYYY-MM-DDTHH:MM:SS`, with the offset when the camera recorded one.
    pub captured_at: Option<String>,
    pub gps: Option<Gps>,
    pub camera_make: Option<String>,
    pub camera_model: Option<String>,
    /// EXIF orientation 1..=8.
    pub orientation: Option<u16>,
    pub gimbal: Option<Gimbal>,
}

/// XMP packets sit near the start of a photo; a bound keeps a hostile file cheap.
const XMP_SCAN_BYTES: u64 = 512 * 1024;

pub fn read(path: &Path) -> std::io::Result<Exif> {
    let file = std::fs::File::open(path)?;
    let mut head = Vec::new();
    std::fs::File::open(path)?
        .take(XMP_SCAN_BYTES)
        .read_to_end(&mut head)?;
    Ok(parse(&mut BufReader::new(file), &head))
}

/// The metadata of a photo held in memory (the fuzz target's entry point).
pub fn from_bytes(bytes: &[u8]) -> Exif {
    let head = &bytes[..bytes.len().min(XMP_SCAN_BYTES as usize)];
    parse(&mut std::io::Cursor::new(bytes), head)
}

/// EXIF from the container, DJI gimbal angles from the XMP in its first bytes; whatever is
/// unreadable or absurd stays unknown.
fn parse<R: std::io::BufRead + std::io::Seek>(container: &mut R, head: &[u8]) -> Exif {
    let mut out = Exif::default();
    if let Ok(exif) = exif::Reader::new().read_from_container(container) {
        out.captured_at = capture_time(&exif);
        out.gps = gps(&exif);
        out.camera_make = ascii(&exif, Tag::Make);
        out.camera_model = ascii(&exif, Tag::Model);
        out.orientation = exif
            .get_field(Tag::Orientation, In::PRIMARY)
            .and_then(|f| f.value.get_uint(0))
            .and_then(|v| u16::try_from(v).ok())
            .filter(|v| (1..=8).contains(v));
    }
    out.gimbal = dji_gimbal(head);
    out
}

fn ascii(exif: &exif::Exif, tag: Tag) -> Option<String> {
    let field = exif.get_field(tag, In::PRIMARY)?;
    let Value::Ascii(parts) = &field.value else {
        return None;
    };
    let text: String = String::from_utf8_lossy(parts.first()?)
        .chars()
        .filter(|c| !c.is_control())
        .take(128)
        .collect();
    let text = text.trim().to_string();
    (!text.is_empty()).then_some(text)
}

fn capture_time(exif: &exif::Exif) -> Option<String> {
    let field = exif
        .get_field(Tag::DateTimeOriginal, In::PRIMARY)
        .or_else(|| exif.get_field(Tag::DateTime, In::PRIMARY))?;
    let Value::Ascii(parts) = &field.value else {
        return None;
    };
    let dt = exif::DateTime::from_ascii(parts.first()?).ok()?;
    let valid = (1900..=2200).contains(&dt.year)
        && (1..=12).contains(&dt.month)
        && (1..=31).contains(&dt.day)
        && dt.hour < 24
        && dt.minute < 60
        && dt.second < 61;
    if !valid {
        return None;
    }
    let mut text = format!(
        "{:04}-{:02}-{:02}T{:02}:{:02}:{:02}",
        dt.year, dt.month, dt.day, dt.hour, dt.minute, dt.second
    );
    let offset = ascii(exif, Tag::OffsetTimeOriginal).or_else(|| ascii(exif, Tag::OffsetTime));
    if let Some(offset) = offset.filter(|o| is_offset(o)) {
        text.push_str(&offset);
    }
    Some(text)
}

fn is_offset(s: &str) -> bool {
    let b = s.as_bytes();
    b.len() == 6
        && (b[0] == b'+' || b[0] == b'-')
        && b[1..3].iter().all(u8::is_ascii_digit)
        && b[3] == b':'
        && b[4..6].iter().all(u8::is_ascii_digit)
}

fn degrees(exif: &exif::Exif, tag: Tag, ref_tag: Tag, negative: u8) -> Option<f64> {
    let field = exif.get_field(tag, In::PRIMARY)?;
    let Value::Rational(parts) = &field.value else {
        return None;
    };
    if parts.len() < 3 || parts.iter().any(|r| r.denom == 0) {
        return None;
    }
    let value = parts[0].to_f64() + parts[1].to_f64() / 60.0 + parts[2].to_f64() / 3600.0;
    let reference = exif
        .get_field(ref_tag, In::PRIMARY)
        .and_then(|f| match &f.value {
            Value::Ascii(p) => p.first().and_then(|s| s.first().copied()),
            _ => None,
        });
    let sign = if reference.map(|c| c.to_ascii_uppercase()) == Some(negative) {
        -1.0
    } else {
        1.0
    };
    value.is_finite().then_some(sign * value)
}

fn gps(exif: &exif::Exif) -> Option<Gps> {
    let lat = degrees(exif, Tag::GPSLatitude, Tag::GPSLatitudeRef, b'S')?;
    let lon = degrees(exif, Tag::GPSLongitude, Tag::GPSLongitudeRef, b'W')?;
    if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
        return None;
    }
    let alt = exif
        .get_field(Tag::GPSAltitude, In::PRIMARY)
        .and_then(|f| match &f.value {
            Value::Rational(r) if !r.is_empty() && r[0].denom != 0 => Some(r[0].to_f64()),
            _ => None,
        });
    let below = exif
        .get_field(Tag::GPSAltitudeRef, In::PRIMARY)
        .and_then(|f| f.value.get_uint(0))
        == Some(1);
    let alt = alt
        .map(|a| if below { -a } else { a })
        .filter(|a| a.is_finite() && (-12_000.0..=100_000.0).contains(a));
    Some(Gps { lat, lon, alt })
}

/// DJI writes `drone-dji:GimbalYawDegree="+12.30"` (or the element form) in its XMP packet.
pub fn dji_gimbal(bytes: &[u8]) -> Option<Gimbal> {
    let yaw = xmp_number(bytes, "GimbalYawDegree")?;
    let pitch = xmp_number(bytes, "GimbalPitchDegree")?;
    let roll = xmp_number(bytes, "GimbalRollDegree")?;
    let sane = |v: f64| v.is_finite() && (-360.0..=360.0).contains(&v);
    (sane(yaw) && sane(pitch) && sane(roll)).then_some(Gimbal { yaw, pitch, roll })
}

fn xmp_number(bytes: &[u8], name: &str) -> Option<f64> {
    let key = format!("drone-dji:{name}");
    let start = find(bytes, key.as_bytes())? + key.len();
    let rest = &bytes[start..bytes.len().min(start + 64)];
    let rest = std::str::from_utf8(rest).ok().or_else(|| {
        // Cut at the first invalid byte; the number comes well before it.
        let valid = std::str::from_utf8(rest).err()?.valid_up_to();
        std::str::from_utf8(&rest[..valid]).ok()
    })?;
    let rest = rest.trim_start_matches(['=', '"', '\'', '>', ' ']);
    let number: String = rest
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '+' | '-' | '.'))
        .collect();
    number.parse().ok()
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_dji_gimbal_in_both_forms() {
        let attr = br#"<rdf:Description drone-dji:GimbalRollDegree="+0.00" drone-dji:GimbalYawDegree="-12.50" drone-dji:GimbalPitchDegree="-90.00"/>"#;
        assert_eq!(
            dji_gimbal(attr),
            Some(Gimbal {
                yaw: -12.5,
                pitch: -90.0,
                roll: 0.0
            })
        );
        let elem = b"<drone-dji:GimbalYawDegree>10.5</drone-dji:GimbalYawDegree><drone-dji:GimbalPitchDegree>-45</drone-dji:GimbalPitchDegree><drone-dji:GimbalRollDegree>1</drone-dji:GimbalRollDegree>";
        assert_eq!(
            dji_gimbal(elem),
            Some(Gimbal {
                yaw: 10.5,
                pitch: -45.0,
                roll: 1.0
            })
        );
        assert_eq!(dji_gimbal(b"drone-dji:GimbalYawDegree=\"9999\" drone-dji:GimbalPitchDegree=\"0\" drone-dji:GimbalRollDegree=\"0\""), None);
        assert_eq!(dji_gimbal(b"no xmp here"), None);
    }
}

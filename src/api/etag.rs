//! Entity tags: `If-None-Match` answers 304 for what the client already holds, and `If-Match`
//! lets a change go through only onto the version the client read (412 otherwise).

use axum::http::HeaderValue;
use serde::Serialize;
use sha2::{Digest, Sha256};

/// A strong tag for a JSON answer: the hash of what it serialises to, quoted.
pub fn of_json<T: Serialize>(value: &T) -> String {
    let bytes = serde_json::to_vec(value).unwrap_or_default();
    format!("\"{}\"", &hex::encode(Sha256::digest(&bytes))[..32])
}

/// Whether a conditional header (`If-None-Match`, `If-Match`) names `etag` (quoted): `*`, or
/// any tag of its comma-separated list, weak (`W/`) or strong.
pub fn listed(header: Option<&HeaderValue>, etag: &str) -> bool {
    let Some(value) = header.and_then(|v| v.to_str().ok()) else {
        return false;
    };
    value.split(',').map(str::trim).any(|tag| {
        tag == "*"
            || tag.strip_prefix("W/").unwrap_or(tag) == etag.strip_prefix("W/").unwrap_or(etag)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_stars_and_weak_tags_are_read() {
        let h = |s: &str| HeaderValue::from_str(s).unwrap();
        assert!(listed(Some(&h("\"a\"")), "\"a\""));
        assert!(listed(Some(&h("\"b\", \"a\"")), "\"a\""));
        assert!(listed(Some(&h("W/\"a\"")), "\"a\""));
        assert!(listed(Some(&h("*")), "\"a\""));
        assert!(!listed(Some(&h("\"b\"")), "\"a\""));
        assert!(!listed(None, "\"a\""));
        assert_ne!(of_json(&1), of_json(&2));
    }
}

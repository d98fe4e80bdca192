//! tus's checksum extension: what `Upload-Checksum` asks a chunk to hash to.

use axum::http::HeaderMap;
use base64::Engine;
use sha2::Digest;

use crate::error::{ApiError, ApiResult, ErrorCode};

/// The algorithms a chunk may be checked with (`Tus-Checksum-Algorithm`).
pub(super) const CHECKSUMS: &str = "sha1,sha256";

/// What `Upload-Checksum` asks a chunk to hash to.
pub(super) enum Checksum {
    Sha1(sha1::Sha1, Vec<u8>),
    Sha256(sha2::Sha256, Vec<u8>),
}

pub(super) fn checksum(headers: &HeaderMap) -> ApiResult<Option<Checksum>> {
    let Some(raw) = headers.get("upload-checksum") else {
        return Ok(None);
    };
    let bad = || {
        ApiError::new(
            ErrorCode::InvalidParameter,
            "`Upload-Checksum` is not `<algorithm> <base64>`",
        )
    };
    let raw = raw.to_str().map_err(|_| bad())?;
    let (algorithm, value) = raw.trim().split_once(' ').ok_or_else(bad)?;
    let expected = base64::engine::general_purpose::STANDARD
        .decode(value.trim())
        .map_err(|_| bad())?;
    match algorithm {
        "sha1" => Ok(Some(Checksum::Sha1(sha1::Sha1::new(), expected))),
        "sha256" => Ok(Some(Checksum::Sha256(sha2::Sha256::new(), expected))),
        other => Err(ApiError::new(
            ErrorCode::UnsupportedChecksum,
            format!("checksum algorithm `{other}` is not one of {CHECKSUMS}"),
        )),
    }
}

impl Checksum {
    pub(super) fn update(&mut self, chunk: &[u8]) {
        match self {
            Checksum::Sha1(h, _) => h.update(chunk),
            Checksum::Sha256(h, _) => h.update(chunk),
        }
    }

    /// Whether the bytes seen hash to what was asked.
    pub(super) fn matches(self) -> bool {
        match self {
            Checksum::Sha1(h, expected) => h.finalize().as_slice() == expected.as_slice(),
            Checksum::Sha256(h, expected) => h.finalize().as_slice() == expected.as_slice(),
        }
    }
}

//! Pure computation on images: no database, no HTTP.

pub mod decode;
pub mod exif;
pub mod geometry;
pub mod runtime;

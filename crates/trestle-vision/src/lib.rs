//! Pure computation on images: no database, no HTTP.

pub mod decode;
pub mod descriptor;
pub mod detect;
pub mod exif;
pub mod features;
pub mod geometry;
pub mod joining;
pub mod manifest;
pub mod matching;
pub mod onnx;
pub mod runtime;
pub mod scale;
pub mod votes;

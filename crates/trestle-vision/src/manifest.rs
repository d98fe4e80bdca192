//! The model manifest, `models/models.toml`: what each model is, where its file lies and the
//! hash it must have. Task-specific keys belong to the detection code that reads them.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::{Digest, Sha256};

/// One entry of `models.toml`. Task-specific keys (classes, thresholds, …) belong to the
/// detection code that reads them; the loader needs only these.
#[derive(Debug, Clone, Deserialize)]
pub struct ModelEntry {
    pub name: String,
    pub file: PathBuf,
    pub task: String,
    pub sha256: String,
    /// The model's fixed input, `[width, height]` (descriptor models need it).
    #[serde(default)]
    pub input_size: Option<[u32; 2]>,
    /// `semantic` and `instance`: the output classes in order (index 0 background).
    #[serde(default)]
    pub classes: Vec<String>,
    /// The classes reported as detections (default: every class but the first).
    #[serde(default)]
    pub detect: Vec<String>,
    /// Per-class probability thresholds (default 0.5).
    #[serde(default)]
    pub thresholds: std::collections::HashMap<String, f32>,
    /// `semantic`: per-class hysteresis. A region is seeded at the class's threshold and grows
    /// through the pixels at or above this lower one (default: no growth).
    #[serde(default)]
    pub continue_thresholds: std::collections::HashMap<String, f32>,
    /// `semantic`: per class, fragments whose skeleton ends lie within this many pixels and
    /// point at each other are one detection (default: no joining). See `vision::joining`.
    #[serde(default)]
    pub join_gaps: std::collections::HashMap<String, f64>,
    /// `semantic`: per class, a fragment whose skeleton end points at another fragment's
    /// skeleton within this many pixels joins it (a branch; needs a join gap; default none).
    #[serde(default)]
    pub branch_gaps: std::collections::HashMap<String, f64>,
    /// `semantic`: per class, a detection whose skeleton is shorter than this many pixels
    /// after joining is dropped (default: none). Short pieces beside a crack are what is
    /// left of it after joining, or texture; they are counted as cracks of their own.
    #[serde(default)]
    pub min_lengths: std::collections::HashMap<String, f64>,
    /// Input normalisation of RGB in [0, 1]: (x - mean) / std, per channel.
    #[serde(default)]
    pub mean: Option<[f32; 3]>,
    #[serde(default)]
    pub std: Option<[f32; 3]>,
    /// `softmax` (default), `sigmoid` or `none` (the output is probabilities).
    #[serde(default)]
    pub activation: Option<String>,
    /// Regions smaller than this many pixels are dropped (default 30).
    #[serde(default)]
    pub min_area: Option<u64>,
    /// `semantic`: a photo longer than this is scaled down to it before tiling, and the
    /// probabilities scaled back up to the photo (default: native scale). For objects far
    /// larger than a tile's detail, such as rulers; never for thin cracks.
    #[serde(default)]
    pub max_side: Option<u32>,
    /// `semantic`, coarse to fine: a photo larger than a tile is first run scaled down by this
    /// factor, and at full resolution only on the tiles where that coarse pass reaches
    /// `coarse_threshold` for a reported class (see `Segmenter::probabilities_gated`). With
    /// `max_side`, both passes are of the photo scaled down to it (`Segmenter::scaled`).
    #[serde(default)]
    pub coarse_scale: Option<f32>,
    /// The coarse pass's probability that opens a tile to the full-resolution pass.
    #[serde(default)]
    pub coarse_threshold: Option<f32>,
    /// Recorded on each detection; default: the start of the SHA-256.
    #[serde(default)]
    pub version: Option<String>,
    /// A quantized model's full-precision original, run instead of `file` where
    /// `detection.full_precision` is set (the reference path). Needs `reference_sha256`.
    #[serde(default)]
    pub reference_file: Option<PathBuf>,
    #[serde(default)]
    pub reference_sha256: Option<String>,
}

impl ModelEntry {
    /// The manifest's `version`, else the first 12 hex digits of the file's SHA-256.
    pub fn version(&self) -> String {
        self.version
            .clone()
            .unwrap_or_else(|| self.sha256.chars().take(12).collect())
    }

    /// The entry as it runs: with `full_precision`, a quantized model's `reference_file` (and
    /// its hash, hence its default version) in place of `file`. A reference named without its
    /// hash is refused.
    pub fn in_use(&self, full_precision: bool) -> Result<ModelEntry, String> {
        match (&self.reference_file, &self.reference_sha256) {
            (Some(file), Some(sha256)) if full_precision => Ok(ModelEntry {
                file: file.clone(),
                sha256: sha256.clone(),
                ..self.clone()
            }),
            (Some(_), None) | (None, Some(_)) => Err(format!(
                "{}: reference_file and reference_sha256 go together",
                self.name
            )),
            _ => Ok(self.clone()),
        }
    }
}

#[derive(Debug, Clone, Default, Deserialize)]
pub struct Manifest {
    #[serde(default, rename = "model")]
    pub models: Vec<ModelEntry>,
}

pub fn read_manifest(models_dir: &Path) -> Result<Manifest, String> {
    let path = models_dir.join("models.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

pub(crate) fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher)?;
    Ok(hex::encode(hasher.finalize()))
}

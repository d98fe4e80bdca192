//! The ONNX Runtime library and the model manifest (`models/models.toml`): loaded once at
//! start-up, and reported by `/readyz`.

use std::path::{Path, PathBuf};

pub use crate::config::ExecutionProvider;
use std::sync::OnceLock;

use serde::{Deserialize, Serialize};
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
    /// `coarse_threshold` for a reported class (see `Segmenter::probabilities_gated`).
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

/// How the models are loaded.
#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    /// Sessions of each model, one per CPU worker: how many may run at once.
    pub sessions: usize,
    /// Where they run, if this library has it (`detection.execution_provider`).
    pub provider: ExecutionProvider,
    /// Quantized models replaced by their full-precision references (`detection.full_precision`).
    pub full_precision: bool,
}

impl LoadOptions {
    /// One session on the CPU, every model as the default configuration runs it (what benches
    /// and tests load).
    pub fn one_cpu_session() -> Self {
        crate::config::DetectionConfig::default().load_options(1)
    }
}

#[derive(Debug, Clone, Default, Deserialize)]
pub struct Manifest {
    #[serde(default, rename = "model")]
    pub models: Vec<ModelEntry>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ModelStatus {
    pub name: String,
    pub task: String,
    pub loaded: bool,
    pub error: Option<String>,
    /// The manifest's `version`, else the start of the file's SHA-256.
    pub version: Option<String>,
    pub classes: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RuntimeStatus {
    /// The loaded ONNX Runtime's build string, or why it could not be loaded.
    pub onnxruntime: Result<String, String>,
    pub models: Vec<ModelStatus>,
    /// The retrieval descriptor (a `descriptor` model), ready to run.
    #[serde(skip)]
    pub descriptor: Option<std::sync::Arc<super::descriptor::Descriptor>>,
    /// The detection models (`semantic`), ready to run, in manifest order.
    #[serde(skip)]
    pub segmenters: Vec<std::sync::Arc<super::detect::Segmenter>>,
    /// Where the models run: the provider asked for, or the CPU it fell back to, and why.
    pub execution_provider: ProviderInUse,
}

/// The execution provider the sessions were opened with.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ProviderInUse {
    /// `cpu` or `cuda`.
    pub running: ExecutionProvider,
    /// Why the CPU runs what another provider was asked for.
    pub fallback: Option<String>,
}

impl ProviderInUse {
    /// What this ONNX Runtime library can give for `requested` (needs the library loaded).
    pub fn choose(requested: ExecutionProvider) -> Self {
        let cpu = |why: String| {
            tracing::warn!(
                requested = requested.name(),
                "detection.execution_provider: {why}; every model runs on the CPU"
            );
            Self {
                running: ExecutionProvider::Cpu,
                fallback: Some(why),
            }
        };
        match requested {
            ExecutionProvider::Cpu => Self {
                running: ExecutionProvider::Cpu,
                fallback: None,
            },
            ExecutionProvider::Cuda => {
                use ort::ep::ExecutionProvider as _;
                match ort::ep::CUDA::is_available() {
                    Ok(true) => Self {
                        running: ExecutionProvider::Cuda,
                        fallback: None,
                    },
                    Ok(false) => cpu(format!(
                        "this ONNX Runtime build ({}) has no CUDA execution provider",
                        ort::info()
                    )),
                    Err(e) => cpu(format!(
                        "the CUDA execution provider could not be queried: {e}"
                    )),
                }
            }
        }
    }
}

impl ModelStatus {
    /// What the manifest says of a model, not yet loaded.
    fn of(m: &ModelEntry) -> Self {
        Self {
            name: m.name.clone(),
            task: m.task.clone(),
            loaded: false,
            error: None,
            version: Some(m.version()),
            classes: m.classes.clone(),
        }
    }
}

impl RuntimeStatus {
    pub fn ready(&self) -> bool {
        self.onnxruntime.is_ok() && self.models.iter().all(|m| m.loaded)
    }
}

/// One model's sessions, one per CPU worker (`Session::run` takes `&mut self`).
pub struct Sessions(Vec<std::sync::Mutex<ort::session::Session>>);

impl Sessions {
    pub fn new(sessions: Vec<ort::session::Session>) -> Self {
        Self(sessions.into_iter().map(std::sync::Mutex::new).collect())
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// A free session if there is one; otherwise waits for the first.
    pub fn get(&self) -> std::sync::MutexGuard<'_, ort::session::Session> {
        self.0
            .iter()
            .find_map(|s| s.try_lock().ok())
            .unwrap_or_else(|| {
                self.0[0]
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
            })
    }
}

static ORT: OnceLock<Result<(ort::environment::Environment, String), String>> = OnceLock::new();

/// Loads the shared library once per process (ONNX Runtime allows one environment).
pub fn environment(library: &Path) -> Result<&'static ort::environment::Environment, String> {
    ORT.get_or_init(|| {
        if !library.exists() {
            return Err(format!(
                "ONNX Runtime library {} not found (run scripts/bootstrap)",
                library.display()
            ));
        }
        let builder = ort::init_from(library).map_err(|e| e.to_string())?;
        let env = builder
            .with_name("trestle")
            .with_telemetry(false)
            .build()
            .map_err(|e| e.to_string())?;
        Ok((env, ort::info().to_string()))
    })
    .as_ref()
    .map(|(env, _)| env)
    .map_err(Clone::clone)
}

pub fn init_onnxruntime(library: &Path) -> Result<String, String> {
    environment(library)?;
    Ok(ORT
        .get()
        .and_then(|r| r.as_ref().ok())
        .map(|(_, info)| info.clone())
        .unwrap_or_default())
}

pub fn read_manifest(models_dir: &Path) -> Result<Manifest, String> {
    let path = models_dir.join("models.toml");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    std::io::copy(&mut file, &mut hasher)?;
    Ok(hex::encode(hasher.finalize()))
}

/// A session as every model runs here: one intra-op thread, no spinning (the workers share
/// the cores), on `provider` (a CUDA session that cannot be made is made on the CPU, with a
/// warning).
pub fn open_session(
    env: &ort::environment::Environment,
    path: &Path,
    provider: ExecutionProvider,
) -> Result<ort::session::Session, ort::Error> {
    let builder = ort::session::Session::builder(env)?
        .with_intra_op_spinning(false)?
        .with_intra_threads(1)?;
    let mut builder = match provider {
        ExecutionProvider::Cpu => builder,
        ExecutionProvider::Cuda => {
            match builder
                .with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()])
            {
                Ok(b) => b,
                Err(e) => {
                    tracing::warn!(
                        model = %path.display(),
                        "the CUDA execution provider failed ({e}); this model runs on the CPU"
                    );
                    e.recover()
                }
            }
        }
    };
    builder.commit_from_file(path)
}

/// Checks the model's hash and that ONNX Runtime accepts it: its first session.
fn load_model(
    env: &ort::environment::Environment,
    models_dir: &Path,
    entry: &ModelEntry,
    provider: ExecutionProvider,
) -> Result<ort::session::Session, String> {
    let path = models_dir.join(&entry.file);
    let digest = sha256_file(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    if !digest.eq_ignore_ascii_case(&entry.sha256) {
        return Err(format!(
            "{}: sha256 {digest} does not match the manifest",
            path.display()
        ));
    }
    open_session(env, &path, provider).map_err(|e| e.to_string())
}

/// Loads ONNX Runtime and every model of the manifest, as `options` say.
pub fn load(models_dir: &Path, library: &Path, options: LoadOptions) -> RuntimeStatus {
    let LoadOptions {
        sessions,
        provider: requested,
        full_precision,
    } = options;
    let onnxruntime = init_onnxruntime(library);
    let execution_provider = if onnxruntime.is_ok() {
        ProviderInUse::choose(requested)
    } else {
        ProviderInUse {
            running: ExecutionProvider::Cpu,
            fallback: Some("ONNX Runtime is not loaded".into()),
        }
    };
    let provider = execution_provider.running;
    let manifest = read_manifest(models_dir);
    let mut descriptor = None;
    let mut segmenters = Vec::new();
    let models = match (&onnxruntime, manifest) {
        (_, Err(error)) => vec![ModelStatus {
            name: "models.toml".into(),
            task: "manifest".into(),
            loaded: false,
            error: Some(error),
            version: None,
            classes: Vec::new(),
        }],
        (Ok(_), Ok(manifest)) => manifest
            .models
            .iter()
            .map(|listed| {
                let in_use = listed.in_use(full_precision);
                let m = in_use.as_ref().unwrap_or(listed);
                let result = in_use.as_ref().map_err(Clone::clone).and_then(|_| {
                    let env = environment(library)?;
                    let first = load_model(env, models_dir, m, provider)?;
                    if m.task == "descriptor" {
                        let d = load_descriptor(env, models_dir, m, first, sessions, provider)?;
                        descriptor = Some(std::sync::Arc::new(d));
                    } else if m.task == "semantic" || m.task == "instance" {
                        let all = more_sessions(env, models_dir, m, first, sessions, provider)?;
                        let s = super::detect::Segmenter::new(m, all).map_err(|e| e.to_string())?;
                        segmenters.push(std::sync::Arc::new(s));
                    } else {
                        return Err(format!(
                            "{}: task {:?} is not supported here (semantic, instance, descriptor)",
                            m.name, m.task
                        ));
                    }
                    Ok(())
                });
                ModelStatus {
                    loaded: result.is_ok(),
                    error: result.err(),
                    ..ModelStatus::of(m)
                }
            })
            .collect(),
        (Err(_), Ok(manifest)) => manifest
            .models
            .iter()
            .map(|m| ModelStatus {
                error: Some("ONNX Runtime is not loaded".into()),
                ..ModelStatus::of(m)
            })
            .collect(),
    };
    RuntimeStatus {
        onnxruntime,
        models,
        descriptor,
        segmenters,
        execution_provider,
    }
}

/// The first session and `sessions - 1` more of the same model (one per CPU worker).
fn more_sessions(
    env: &ort::environment::Environment,
    models_dir: &Path,
    m: &ModelEntry,
    first: ort::session::Session,
    sessions: usize,
    provider: ExecutionProvider,
) -> Result<Vec<ort::session::Session>, String> {
    let path = models_dir.join(&m.file);
    let mut all = vec![first];
    for _ in 1..sessions.max(1) {
        all.push(open_session(env, &path, provider).map_err(|e| e.to_string())?);
    }
    Ok(all)
}

fn load_descriptor(
    env: &ort::environment::Environment,
    models_dir: &Path,
    m: &ModelEntry,
    first: ort::session::Session,
    sessions: usize,
    provider: ExecutionProvider,
) -> Result<super::descriptor::Descriptor, String> {
    let [w, h] = m
        .input_size
        .ok_or_else(|| format!("{}: a descriptor model needs input_size = [w, h]", m.name))?;
    let all = more_sessions(env, models_dir, m, first, sessions, provider)?;
    Ok(super::descriptor::Descriptor::new(all, &m.name, (w, h)))
}

//! Loading at start-up: ONNX Runtime and every model of the manifest, as the configuration
//! says; what loaded is reported by `/readyz`.

use std::path::Path;

use serde::Serialize;

use crate::manifest::{read_manifest, sha256_file, ModelEntry};
use crate::onnx::{environment, init_onnxruntime, open_session, ExecutionProvider, ProviderInUse};

/// Whether quantized models are replaced by their full-precision references unless configured
/// otherwise (`detection.full_precision`): on CPUs without VNNI or AMX the INT8 crack model is
/// no faster and a little less accurate.
pub const FULL_PRECISION_BY_DEFAULT: bool = true;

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
        Self {
            sessions: 1,
            provider: ExecutionProvider::Cpu,
            full_precision: FULL_PRECISION_BY_DEFAULT,
        }
    }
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

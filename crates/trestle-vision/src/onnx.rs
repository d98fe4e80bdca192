//! ONNX Runtime itself, knowing no model: the library loaded once, sessions opened as every
//! model runs here, the execution provider that could be had, and a model's pool of sessions.

use std::path::Path;
use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

/// `detection.execution_provider`.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProvider {
    #[default]
    Cpu,
    Cuda,
}

impl ExecutionProvider {
    pub fn name(self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
        }
    }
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

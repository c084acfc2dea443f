//! Finding and loading ONNX Runtime, and building sessions.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::OnnxError;

/// The onnxruntime version `scripts/install-ort.sh` installs (any >= 1.31 works with `api-31`).
pub const ORT_VERSION: &str = "1.32.0";

/// Graph optimization level ONNX Runtime applies when it loads a model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OptLevel {
    /// No graph rewrites.
    Disable,
    /// Constant folding and redundant-node elimination.
    Basic,
    /// Basic plus fusions (layer norm, GELU, MatMul+Add, ...).
    Extended,
    /// Extended plus memory-layout rewrites.
    Layout,
    /// Everything (ONNX Runtime's own default, and ours).
    #[default]
    All,
}

impl OptLevel {
    /// Parses `disable | basic | extended | layout | all`.
    pub fn parse(s: &str) -> Option<OptLevel> {
        Some(match s {
            "disable" => OptLevel::Disable,
            "basic" => OptLevel::Basic,
            "extended" => OptLevel::Extended,
            "layout" => OptLevel::Layout,
            "all" => OptLevel::All,
            _ => return None,
        })
    }

    fn ort(self) -> ort::session::builder::GraphOptimizationLevel {
        use ort::session::builder::GraphOptimizationLevel as G;
        match self {
            OptLevel::Disable => G::Disable,
            OptLevel::Basic => G::Level1,
            OptLevel::Extended => G::Level2,
            OptLevel::Layout => G::Level3,
            OptLevel::All => G::All,
        }
    }
}

/// Session settings. Every field maps to one ONNX Runtime session option; none of them changes
/// a model's outputs except through kernel choice, and `deterministic` pins that.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RuntimeOptions {
    /// Intra-op threads per session. 1 by default: on 2-core machines 2 threads made p90
    /// latency several times worse (measured with `wasd bench`).
    pub intra_threads: usize,
    /// Ask ONNX Runtime for deterministic kernels.
    pub deterministic: bool,
    /// Graph optimization level (default: all, ONNX Runtime's default).
    pub optimization: OptLevel,
    /// Memory-pattern planning (ONNX Runtime default: on).
    pub memory_pattern: bool,
    /// The CPU memory arena (ONNX Runtime default: on).
    pub cpu_arena: bool,
    /// Whether idle intra-op threads spin (`session.intra_op.allow_spinning`; ONNX Runtime
    /// default: on). Only matters with `intra_threads > 1`.
    pub spinning: bool,
    /// Weight pre-packing for MatMul/Gemm kernels (ONNX Runtime default: on).
    pub prepacking: bool,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        RuntimeOptions {
            intra_threads: 1,
            deterministic: true,
            optimization: OptLevel::All,
            memory_pattern: true,
            cpu_arena: true,
            spinning: true,
            prepacking: true,
        }
    }
}

static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();

fn candidates() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(dir) = std::env::var("WASD_ROOT") {
        roots.push(PathBuf::from(dir));
    }
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().map(Path::to_path_buf));
    }
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    // The workspace this crate was built in (tests, benches, `cargo run`).
    roots.extend(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .ancestors()
            .map(Path::to_path_buf),
    );
    let mut out = Vec::new();
    for r in roots {
        let p = r
            .join(".ort/onnxruntime/capi")
            .join(format!("libonnxruntime.so.{ORT_VERSION}"));
        if !out.contains(&p) {
            out.push(p);
        }
    }
    out
}

/// Where the library will be loaded from: `ORT_DYLIB_PATH`, else the first `.ort/` found.
pub fn find_library() -> Result<PathBuf, OnnxError> {
    if let Ok(p) = std::env::var("ORT_DYLIB_PATH") {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(OnnxError::RuntimeMissing {
                searched: format!("ORT_DYLIB_PATH={} (no such file)", p.display()),
                version: ORT_VERSION,
            })
        };
    }
    let c = candidates();
    c.iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| OnnxError::RuntimeMissing {
            searched: format!(
                "ORT_DYLIB_PATH unset; {}",
                c.iter()
                    .take(4)
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            version: ORT_VERSION,
        })
}

/// Loads the library once per process and returns the shared environment.
pub fn environment() -> Result<&'static ort::environment::Environment, OnnxError> {
    let path = find_library()?;
    let r = ENV.get_or_init(|| {
        let builder = ort::init_from(&path).map_err(|e| e.to_string())?;
        builder.with_name("wasd").build().map_err(|e| e.to_string())
    });
    r.as_ref().map_err(|reason| OnnxError::RuntimeLoad {
        path,
        reason: reason.clone(),
        version: ORT_VERSION,
    })
}

/// Builds a session for `path` with `opts`.
pub fn session(path: &Path, opts: &RuntimeOptions) -> Result<ort::session::Session, OnnxError> {
    let env = environment()?;
    let err = |e: ort::Error| OnnxError::Session {
        file: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut b = ort::session::Session::builder(env)
        .map_err(err)?
        .with_intra_threads(opts.intra_threads.max(1))
        .map_err(|e| err(e.into()))?
        .with_inter_threads(1)
        .map_err(|e| err(e.into()))?
        .with_optimization_level(opts.optimization.ort())
        .map_err(|e| err(e.into()))?
        .with_memory_pattern(opts.memory_pattern)
        .map_err(|e| err(e.into()))?
        .with_prepacking(opts.prepacking)
        .map_err(|e| err(e.into()))?;
    if opts.intra_threads > 1 {
        b = b
            .with_intra_op_spinning(opts.spinning)
            .map_err(|e| err(e.into()))?;
    }
    if !opts.cpu_arena {
        b = b
            .with_execution_providers([ort::ep::CPU::default().with_arena_allocator(false).build()])
            .map_err(|e| err(e.into()))?;
    }
    if opts.deterministic {
        b = b
            .with_deterministic_compute(true)
            .map_err(|e| err(e.into()))?;
    }
    b.commit_from_file(path).map_err(err)
}

//! # wasd-onnx
//!
//! ONNX Runtime plumbing shared by the ONNX targets, drafters and world biases:
//!
//! * [`runtime`]: finds `libonnxruntime.so` (the `ORT_DYLIB_PATH` variable, then the project's
//!   `.ort/` folder filled by `scripts/install-ort.sh` from the PyPI `onnxruntime` wheel), loads
//!   it once with `ort`'s `load-dynamic`, and builds sessions (one intra-op thread by default).
//! * [`manifest`]: the model directory's `manifest.json` (format `wasd-model/1`, see
//!   `docs/MODEL_CONTRACT.md`).
//! * [`Model`]: a session plus the manifest's declaration of its tensors, validated at load:
//!   every declared input/output must exist with the declared dtype and fixed dimensions.
//!
//! Errors name the file, the tensor and what was expected.

pub mod image;
pub mod manifest;
pub mod runtime;

use std::path::{Path, PathBuf};

pub use manifest::{Dim, TensorSpec, TensorTable};
pub use ort;
pub use runtime::{OptLevel, RuntimeOptions, ORT_VERSION};

/// Errors from the runtime, manifests and sessions.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    /// No ONNX Runtime library was found.
    #[error(
        "ONNX Runtime library not found (looked in: {searched}). Run `./scripts/install-ort.sh` \
         (installs onnxruntime=={version} from PyPI into .ort/) or set ORT_DYLIB_PATH to \
         libonnxruntime.so"
    )]
    RuntimeMissing {
        /// The places searched.
        searched: String,
        /// The version wasd is built for.
        version: &'static str,
    },
    /// The library exists but could not be loaded (often: the wrong version).
    #[error(
        "could not load ONNX Runtime from {path}: {reason} (wasd needs onnxruntime >= 1.31; \
         `./scripts/install-ort.sh` installs {version})"
    )]
    RuntimeLoad {
        /// Library path.
        path: PathBuf,
        /// The loader's message.
        reason: String,
        /// The version wasd is built for.
        version: &'static str,
    },
    /// A file the manifest names does not exist.
    #[error("{what}: file {path} does not exist")]
    FileMissing {
        /// What the file is for.
        what: String,
        /// Its path.
        path: PathBuf,
    },
    /// The manifest is unreadable or inconsistent.
    #[error("manifest {path}: {reason}")]
    Manifest {
        /// Manifest path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// ONNX Runtime refused to load the model.
    #[error("{file}: ONNX Runtime could not load the model: {reason}")]
    Session {
        /// Model file.
        file: PathBuf,
        /// ONNX Runtime's message.
        reason: String,
    },
    /// A declared tensor is missing from the model.
    #[error("{file}: the model has no {direction} named `{tensor}` (it has: {available})")]
    MissingTensor {
        /// Model file.
        file: PathBuf,
        /// `input` or `output`.
        direction: &'static str,
        /// Tensor name.
        tensor: String,
        /// The names it does have.
        available: String,
    },
    /// The model has a tensor the manifest does not declare, and would need to be fed (e.g. a
    /// vision encoder with a `proprio` input under a manifest without `proprio`).
    #[error("{file}: the model has an {direction} `{tensor}` ({found}), but {reason}")]
    UndeclaredTensor {
        /// Model file.
        file: PathBuf,
        /// `input` or `output`.
        direction: &'static str,
        /// Tensor name.
        tensor: String,
        /// What the model has.
        found: String,
        /// What the manifest says instead, and what to do.
        reason: String,
    },
    /// A tensor's dtype or shape differs from the declaration.
    #[error("{file}: {direction} `{tensor}` is {found}, expected {expected}")]
    TensorMismatch {
        /// Model file.
        file: PathBuf,
        /// `input` or `output`.
        direction: &'static str,
        /// Tensor name.
        tensor: String,
        /// What the manifest declares.
        expected: String,
        /// What the model has.
        found: String,
    },
    /// The image cannot be used.
    #[error("image: {0}")]
    Image(String),
    /// Running the model failed.
    #[error("{file}: inference failed: {reason}")]
    Run {
        /// Model file.
        file: PathBuf,
        /// ONNX Runtime's message.
        reason: String,
    },
    /// A model output has an unexpected shape at run time.
    #[error("{file}: output `{tensor}` has shape {found:?}, expected {expected}")]
    OutputShape {
        /// Model file.
        file: PathBuf,
        /// Tensor name.
        tensor: String,
        /// What was expected.
        expected: String,
        /// What came out.
        found: Vec<i64>,
    },
}

/// dtype names as the manifest writes them (`float32`, `int64`, …) for an ORT element type.
pub fn dtype_name(t: ort::value::TensorElementType) -> String {
    use ort::value::TensorElementType as T;
    match t {
        T::Float32 => "float32".into(),
        T::Float16 => "float16".into(),
        T::Float64 => "float64".into(),
        T::Bfloat16 => "bfloat16".into(),
        T::Int64 => "int64".into(),
        T::Int32 => "int32".into(),
        T::Int8 => "int8".into(),
        T::Uint8 => "uint8".into(),
        T::Bool => "bool".into(),
        other => other.to_string(),
    }
}

/// A loaded ONNX model: its session and its path, validated against a [`TensorTable`].
pub struct Model {
    /// The session (`run` takes `&mut self`: one model per worker).
    pub session: ort::session::Session,
    /// The file it was loaded from.
    pub path: PathBuf,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model").field("path", &self.path).finish()
    }
}

impl Model {
    /// Loads `path` and checks it against `spec` (when given).
    pub fn load(
        path: &Path,
        what: &str,
        spec: Option<&TensorTable>,
        opts: &RuntimeOptions,
    ) -> Result<Model, OnnxError> {
        if !path.is_file() {
            return Err(OnnxError::FileMissing {
                what: what.to_string(),
                path: path.to_path_buf(),
            });
        }
        let session = runtime::session(path, opts)?;
        let model = Model {
            session,
            path: path.to_path_buf(),
        };
        if let Some(spec) = spec {
            model.validate(spec)?;
        }
        Ok(model)
    }

    /// Checks declared names, dtypes and fixed dimensions against the session.
    pub fn validate(&self, spec: &TensorTable) -> Result<(), OnnxError> {
        check_outlets(&self.path, "input", self.session.inputs(), &spec.inputs)?;
        check_outlets(&self.path, "output", self.session.outputs(), &spec.outputs)
    }

    /// Does the model have an input of this name?
    pub fn has_input(&self, name: &str) -> bool {
        self.session.inputs().iter().any(|o| o.name() == name)
    }

    /// The names of the model's inputs, comma-separated (for error messages).
    pub fn input_names(&self) -> String {
        self.session
            .inputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// The input `name` as `float32 [?, 2]` (`?` for a dynamic dimension), if the model has it.
    pub fn describe_input(&self, name: &str) -> Option<String> {
        self.session
            .inputs()
            .iter()
            .find(|o| o.name() == name)
            .map(|o| describe_type(o.dtype()))
    }

    /// The input `name`'s element type and dimensions (`-1` for a dynamic one), if it is a tensor
    /// input of the model.
    pub fn input_shape(&self, name: &str) -> Option<(String, Vec<i64>)> {
        let o = self.session.inputs().iter().find(|o| o.name() == name)?;
        let t = o.dtype();
        Some((
            dtype_name(t.tensor_type()?),
            t.tensor_shape()?.iter().copied().collect(),
        ))
    }

    /// Runs the session, naming this file in errors.
    pub fn run<'s, 'i, 'v: 'i, const N: usize>(
        &'s mut self,
        inputs: impl Into<ort::session::SessionInputs<'i, 'v, N>>,
    ) -> Result<ort::session::SessionOutputs<'s>, OnnxError> {
        let path = &self.path;
        self.session.run(inputs).map_err(|e| OnnxError::Run {
            file: path.clone(),
            reason: e.to_string(),
        })
    }

    /// Maps an ORT error from running this model.
    pub fn run_error(&self, e: impl std::fmt::Display) -> OnnxError {
        OnnxError::Run {
            file: self.path.clone(),
            reason: e.to_string(),
        }
    }

    /// Describes every input and output (`name: dtype [dims]`), for `wasd inspect`.
    pub fn describe(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (dir, list) in [
            ("in ", self.session.inputs()),
            ("out", self.session.outputs()),
        ] {
            for o in list {
                out.push(format!("{dir} {}: {}", o.name(), describe_type(o.dtype())));
            }
        }
        out
    }
}

fn describe_type(t: &ort::value::ValueType) -> String {
    match (t.tensor_type(), t.tensor_shape()) {
        (Some(ty), Some(shape)) => {
            let dims: Vec<String> = shape
                .iter()
                .map(|&d| if d < 0 { "?".into() } else { d.to_string() })
                .collect();
            format!("{} [{}]", dtype_name(ty), dims.join(", "))
        }
        _ => t.to_string(),
    }
}

fn check_outlets(
    file: &Path,
    direction: &'static str,
    have: &[ort::value::Outlet],
    want: &[TensorSpec],
) -> Result<(), OnnxError> {
    for spec in want {
        let Some(outlet) = have.iter().find(|o| o.name() == spec.name) else {
            return Err(OnnxError::MissingTensor {
                file: file.to_path_buf(),
                direction,
                tensor: spec.name.clone(),
                available: have
                    .iter()
                    .map(|o| o.name().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
            });
        };
        let t = outlet.dtype();
        let mismatch = |found: String| OnnxError::TensorMismatch {
            file: file.to_path_buf(),
            direction,
            tensor: spec.name.clone(),
            expected: spec.describe(),
            found,
        };
        let (Some(ty), Some(shape)) = (t.tensor_type(), t.tensor_shape()) else {
            return Err(mismatch(t.to_string()));
        };
        if dtype_name(ty) != spec.dtype {
            return Err(mismatch(describe_type(t)));
        }
        if shape.len() != spec.shape.len() {
            return Err(mismatch(describe_type(t)));
        }
        for (have, want) in shape.iter().zip(&spec.shape) {
            if let (Dim::Fixed(w), h) = (want, *have) {
                if h >= 0 && h as u64 != *w {
                    return Err(mismatch(describe_type(t)));
                }
            }
        }
    }
    Ok(())
}

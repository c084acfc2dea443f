//! The adapters' error type.

use std::path::PathBuf;

/// Errors of the ONNX adapters, the config and the preprocessing.
#[derive(Debug, thiserror::Error)]
pub enum AdapterError {
    /// Runtime, manifest or session problem.
    #[error(transparent)]
    Onnx(#[from] wasd_onnx::OnnxError),
    /// The tokenizer could not be loaded or failed.
    #[error("tokenizer {path}: {reason}")]
    Tokenizer {
        /// tokenizer.json path.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// The image cannot be used.
    #[error("image: {0}")]
    Image(String),
    /// The observation's robot state does not fit the model's `proprio` (missing, wrong length,
    /// not finite).
    #[error(transparent)]
    Proprio(#[from] wasd_onnx::manifest::ProprioError),
    /// The logits contained NaN / inf.
    #[error("{file}: {source}")]
    Logits {
        /// Model file.
        file: PathBuf,
        /// Which row.
        #[source]
        source: wasd_spec_loop::LogitsError,
    },
    /// Parts that do not fit together (vocabulary, hidden width, action range).
    #[error("incompatible: {0}")]
    Incompatible(String),
    /// The prompt is longer than the model allows.
    #[error("prompt of {len} positions exceeds the model's {max} positions")]
    TooLong {
        /// Prefill length.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// The instruction does not fit the model's positions (found before the prompt is built).
    #[error(transparent)]
    Instruction(#[from] crate::limits::InstructionError),
    /// The config is invalid.
    #[error("config {path}: {reason}")]
    Config {
        /// Config path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A call out of order (e.g. `score` before `prefill`).
    #[error("{0}")]
    State(String),
    /// The codec could not be built.
    #[error(transparent)]
    Codec(#[from] wasd_spec_loop::CodecError),
}

//! # wasd-adapters
//!
//! ONNX Runtime adapters for the wasd loop (model contract: `docs/MODEL_CONTRACT.md`):
//!
//! * [`OnnxTarget`]: vision encoder → (+ world bias) → embeddings → OpenVLA prompt layout →
//!   decoder with KV cache; one-pass chain and tree scoring; KV rollback to the accepted path;
//!   optional cross-frame prefill reuse ([`PrefillReuseConfig`], lossy).
//! * [`OnnxDrafter`]: an EAGLE-style head proposing chains or EAGLE-2 dynamic trees.
//! * [`PolicyConfig`]: the TOML config assembling target, world bias, drafter and verifier.
//! * [`codec_from_manifest`]: the manifest's action codec with its un-normalization statistics.
//! * [`preprocess`] (from `wasd-onnx`): image resizing and normalization; [`Prompter`]: prompt ids through the
//!   model's own `tokenizer.json` (Hugging Face `tokenizers`).

pub mod batch;
mod codebook;
mod codec;
pub mod config;
mod drafter;
pub mod embed;
mod error;
pub mod kv;
pub mod limits;
mod prompt;
pub mod reuse;
mod target;

pub use batch::{BatchEvent, BatchObserver, BatchSettings, Batcher};
pub use codebook::{CodebookCodec, CodebookKind};
pub use codec::codec_from_manifest;
pub use config::{DynPolicy, OnnxPolicy, PolicyConfig};
pub use drafter::{DraftMode, OnnxDrafter};
pub use error::AdapterError;
pub use limits::{InstructionError, PromptBudget, PromptLimit};
pub use prompt::Prompter;
pub use reuse::{PrefillReuseConfig, ReuseCounts};
pub use target::{OnnxTarget, RunTimes, MASKED};
pub use wasd_onnx::image::{preprocess, ImageRef};
pub use wasd_onnx::manifest::{ProprioError, ProprioSpec};
pub use wasd_onnx::RuntimeOptions;

/// The robot-state problem behind a failed query, if that is what failed: an [`OnnxTarget`]
/// refusing `Observation::proprio` (missing, wrong length, not finite). Callers use it to answer
/// such a failure as bad input (Python `ValueError`, HTTP 400) instead of an internal error.
pub fn proprio_error(e: &wasd_spec_loop::SpecError) -> Option<&ProprioError> {
    match e {
        wasd_spec_loop::SpecError::Target { source, .. } => {
            match source.downcast_ref::<AdapterError>() {
                Some(AdapterError::Proprio(p)) => Some(p),
                _ => None,
            }
        }
        _ => None,
    }
}

/// The instruction problem behind a failed query, if that is what failed: an [`OnnxTarget`]
/// refusing a prompt that does not fit its positions ([`InstructionError`], or
/// [`AdapterError::TooLong`] when decoding runs past them). Callers answer it as bad input
/// (Python `ValueError`, HTTP 413) instead of an internal error.
pub fn instruction_error(e: &wasd_spec_loop::SpecError) -> Option<&AdapterError> {
    match e {
        wasd_spec_loop::SpecError::Target { source, .. } => {
            match source.downcast_ref::<AdapterError>() {
                Some(a @ (AdapterError::Instruction(_) | AdapterError::TooLong { .. })) => Some(a),
                _ => None,
            }
        }
        _ => None,
    }
}

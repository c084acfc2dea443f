//! # wasd-adapters
//!
//! ONNX Runtime adapters for the wasd loop (model contract: `docs/MODEL_CONTRACT.md`):
//!
//! * [`OnnxTarget`]: vision encoder → (+ world bias) → embeddings → OpenVLA prompt layout →
//!   decoder with KV cache; one-pass chain and tree scoring; KV rollback to the accepted path.
//! * [`OnnxDrafter`]: an EAGLE-style head proposing chains or EAGLE-2 dynamic trees.
//! * [`PolicyConfig`]: the TOML config assembling target, world bias, drafter and verifier.
//! * [`codec_from_manifest`]: the manifest's action codec with its un-normalization statistics.
//! * [`preprocess`] (from `wasd-onnx`): image resizing and normalization; [`Prompter`]: prompt ids through the
//!   model's own `tokenizer.json` (Hugging Face `tokenizers`).

mod codebook;
mod codec;
pub mod config;
mod drafter;
pub mod embed;
mod error;
pub mod kv;
mod prompt;
mod target;

pub use codebook::{CodebookCodec, CodebookKind};
pub use codec::codec_from_manifest;
pub use config::{DynPolicy, OnnxPolicy, PolicyConfig};
pub use drafter::{DraftMode, OnnxDrafter};
pub use error::AdapterError;
pub use prompt::Prompter;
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

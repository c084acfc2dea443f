//! # wasd-spec-loop
//!
//! The core of wasd: the plug-in traits ([`TargetModel`], [`Drafter`], [`Verifier`],
//! [`WorldBias`], [`ActionCodec`]), draft trees ([`DraftTree`], EAGLE-2 dynamic trees in
//! [`eagle`]), and the generic speculative loop [`Policy`] that runs any combination of them —
//! including the autoregressive baseline — with per-query statistics ([`QueryStats`]).
//!
//! Design decisions:
//!
//! * **Verifiers are pure decisions.** They get the draft, the target's greedy token after every
//!   node and a context, and return a small [`Verdict`] (`path`, `accepted`, [`Tail`]) that the
//!   loop validates and applies. No model, no global randomness.
//! * **One tree type for chains and trees.** A chain is a tree whose nodes each have one child,
//!   so linear and tree drafting share the verification path.
//! * **The loop owns the invariants**: exactly `H` tokens per action, at least one new token per
//!   round, first-rejection replacement, KV rollback to the accepted path, validated verdicts.
//! * **Capabilities are checked at assembly** ([`Policy::new`]): vocabulary agreement, tree
//!   support.
//!
//! Reference: WA-SpecDec, Algorithm 1; Spec-VLA acceptance; EAGLE-2 trees.

pub mod codec;
pub mod eagle;
pub mod logits;
pub mod observation;
pub mod policy;
pub mod shape;
pub mod stats;
#[cfg(any(test, feature = "test-support"))]
pub mod test_support;
pub mod traits;
pub mod tree;

/// Boxed error that plug-ins return; the loop wraps it in a [`SpecError`] naming the stage.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

pub use codec::{ActionCodec, CodecError, NormStats, OpenVlaCodec};
pub use eagle::{Candidate, Eagle2Config, Eagle2Scratch, TreeExpander};
pub use logits::{argmax, argmax_rows, LogitsError};
pub use observation::{ImageView, Observation, ObservationError, PatchEmbeddings};
pub use policy::{ActionOutput, Episode, Policy, SpecError};
pub use shape::{AutoShape, AutoShapeConfig, RoundSample};
pub use stats::{QueryStats, RoundMode, StageTimes, TokenSource};
pub use traits::{
    DraftContext, Drafter, EpisodeState, HiddenRows, NoDrafter, NoWorldBias, Proposal,
    ProposalSource, Tail, TargetInfo, TargetModel, Verdict, Verifier, VerifyContext, VerifyInput,
    WorldBias,
};
pub use tree::{AncestorMask, DraftTree, NodeId, TreeError};

//! The four plug-in traits: [`TargetModel`], [`Drafter`], [`Verifier`], [`WorldBias`].
//!
//! Each has few required methods and defaulted capabilities, takes borrowed context structs, and
//! has blanket impls for `&mut T` and `Box<T>` so that the loop can be generic while
//! applications hold `Box<dyn …>`. A downstream crate adds a verifier or drafter by depending on
//! this crate alone.

use std::any::Any;

use crate::codec::ActionCodec;
use crate::observation::{Observation, PatchEmbeddings};
use crate::tree::{DraftTree, NodeId};
use crate::BoxError;

/// What a target can do, checked when a policy is assembled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TargetInfo {
    /// Logit width (vocabulary size including padding rows).
    pub vocab_size: usize,
    /// Can `score` take a branching tree (additive attention bias), or only chains?
    pub supports_trees: bool,
    /// Does `hidden_rows` return last-layer hidden states (for feature-level drafters)?
    pub exposes_hidden: bool,
}

/// Last-layer hidden states of the positions the target appended to its cache in the latest
/// `prefill` or `commit`, in order. EAGLE-style drafters fuse them with token embeddings.
#[derive(Debug, Clone, Copy)]
pub struct HiddenRows<'a> {
    /// Hidden width.
    pub width: usize,
    /// `rows * width` values.
    pub hidden: &'a [f32],
    /// The input embeddings of the same positions, when the target keeps them.
    pub input_embeds: Option<&'a [f32]>,
    /// Token ids of the same positions where they are tokens (`None` for image positions).
    pub tokens: &'a [Option<u32>],
}

impl HiddenRows<'_> {
    /// Number of positions.
    pub fn rows(&self) -> usize {
        self.hidden.len().checked_div(self.width).unwrap_or(0)
    }
}

/// The target VLA: vision encoding, prefill, one-pass scoring of draft trees, and KV rollback.
///
/// One query: `encode_image`, optional world bias added by the loop, `prefill` (returns the
/// target's greedy first token), then rounds of `score` / `commit`. `score` runs the nodes of a
/// tree (root first) in one pass and writes the target's greedy token after every node,
/// conditioned on that node's root-to-node path; `commit` keeps only the given root-to-node path
/// in the cache. The root of every tree is the last decided token, not yet in the cache.
pub trait TargetModel {
    /// Capabilities and sizes.
    fn info(&self) -> TargetInfo;

    /// Visual patch embeddings `V_t` of the observation.
    fn encode_image(&mut self, obs: &Observation<'_>) -> Result<PatchEmbeddings, BoxError>;

    /// Builds the prompt (text and the given patches, already world-biased), runs the prefill
    /// and returns the target's greedy first token. Starts a fresh cache.
    fn prefill(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
    ) -> Result<u32, BoxError>;

    /// One forward pass over every node of `tree`; writes `target_next[n]` for every node `n`.
    fn score(&mut self, tree: &DraftTree, target_next: &mut Vec<u32>) -> Result<(), BoxError>;

    /// Keeps the scored nodes `kept` (a root-to-node path, root first) in the cache and drops
    /// the rest of the last scored tree.
    fn commit(&mut self, kept: &[NodeId]) -> Result<(), BoxError>;

    /// Can [`TargetModel::prefill_scoring`] run (prefill drafting)? Default: no, and the loop
    /// then runs a plain [`TargetModel::prefill`] instead.
    fn supports_prefill_drafts(&self) -> bool {
        false
    }

    /// Prefill drafting: builds the prompt as [`TargetModel::prefill`] does and scores `tree` in
    /// the same pass. The tree's root stands for the prompt's end (its token is not fed); its
    /// nodes follow the prompt, each seeing the whole prompt and its own ancestors. Writes
    /// `target_next[0]` = the greedy first token (what `prefill` returns) and `target_next[n]`
    /// = the greedy token after node `n`'s path. A following [`TargetModel::commit`] keeps the
    /// whole prompt and the given root-to-node path. Starts a fresh cache.
    fn prefill_scoring(
        &mut self,
        _obs: &Observation<'_>,
        _patches: &PatchEmbeddings,
        _tree: &DraftTree,
        _target_next: &mut Vec<u32>,
    ) -> Result<(), BoxError> {
        Err("this target does not score drafts in its prefill".into())
    }

    /// Hidden states of the positions appended by the latest `prefill` / `commit`.
    fn hidden_rows(&self) -> Option<HiddenRows<'_>> {
        None
    }

    /// Logits `[nodes, vocab]` of the latest `score`, for verifiers that read probabilities.
    fn last_logits(&self) -> Option<&[f32]> {
        None
    }

    /// Are the target's outputs exactly its own? `false` for a target that approximates (reuses
    /// an earlier frame's prefill rows): no policy over it is lossless.
    fn is_exact(&self) -> bool {
        true
    }

    /// Prompt rows the latest `prefill` took from an earlier one instead of computing (0 for a
    /// target that never reuses).
    fn reused_prefill_rows(&self) -> usize {
        0
    }

    /// Called when an episode starts.
    fn reset_episode(&mut self) {}

    /// Does the target keep state across the actions of an episode (an earlier prefill)? See
    /// [`Verifier::has_episode_state`].
    fn has_episode_state(&self) -> bool {
        false
    }

    /// Moves the current episode's state out, leaving the target as after
    /// [`TargetModel::reset_episode`]. `None`: the target keeps no episode state.
    fn take_episode(&mut self) -> Option<EpisodeState> {
        None
    }

    /// Puts back a state that [`TargetModel::take_episode`] of a target built the same way
    /// returned. A state of another kind is an error.
    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        Err(state.foreign("this target keeps no episode state"))
    }
}

/// Where a proposal came from; verifiers may treat sources differently (HeiSD does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ProposalSource {
    /// No drafting (autoregressive decoding).
    #[default]
    None,
    /// A draft model.
    Drafter,
    /// A retrieval store.
    Retrieval,
    /// The episode's previous action, scored in the prefill pass (prefill drafting).
    PreviousAction,
}

/// A drafter's output for one round.
#[derive(Debug, Clone)]
pub struct Proposal {
    /// The draft, rooted at the last decided token.
    pub tree: DraftTree,
    /// Optional per-node draft log-probabilities (index = node id; root 0.0).
    pub logp: Vec<f32>,
    /// Where the draft came from.
    pub source: ProposalSource,
    /// Drafter forward passes spent on this proposal.
    pub passes: u32,
    /// A similarity score a retrieval drafter attaches (used by verify-skip rules).
    pub similarity: Option<f32>,
}

impl Proposal {
    /// An empty proposal (root only).
    pub fn new(root: u32) -> Self {
        Proposal {
            tree: DraftTree::new(root),
            logp: Vec::new(),
            source: ProposalSource::None,
            passes: 0,
            similarity: None,
        }
    }

    /// Clears back to the root, keeping allocations.
    pub fn reset(&mut self, root: u32) {
        self.tree.reset(root);
        self.logp.clear();
        self.source = ProposalSource::None;
        self.passes = 0;
        self.similarity = None;
    }
}

/// What a drafter sees when asked for a proposal.
#[derive(Debug, Clone, Copy)]
pub struct DraftContext<'a> {
    /// The root: last decided token.
    pub root: u32,
    /// Action tokens decided so far in this action, root last.
    pub committed: &'a [u32],
    /// Deepest useful draft: tokens still missing after the root.
    pub max_depth: usize,
    /// The target's hidden states appended since the previous round (prefill rows in round 0).
    pub hidden: Option<HiddenRows<'a>>,
    /// The observation of this query.
    pub observation: &'a Observation<'a>,
    /// Its (world-biased) patch embeddings, e.g. for retrieval keys.
    pub patches: &'a PatchEmbeddings,
    /// Round index within the action (0 = first after prefill).
    pub round: usize,
}

/// Proposes draft tokens: a chain or a tree rooted at the last decided token.
pub trait Drafter {
    /// Writes a proposal into `out` (already reset to the root).
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError>;

    /// Does this drafter ever propose branching trees? Checked against the target's capability.
    fn proposes_trees(&self) -> bool {
        false
    }

    /// Vocabulary size the drafter's tokens come from, checked against the target's.
    fn vocab_size(&self) -> Option<usize> {
        None
    }

    /// Called after each round with the accepted tokens (root excluded) and the tail tokens.
    fn commit(&mut self, _accepted: &[u32], _tail: &[u32]) {}

    /// Called with the finished action's tokens and its decoded (un-normalized) action, after
    /// the last round of every query. Kinematics-aware drafters (HeiSD's hybrid boundary) track
    /// the executed trajectory here.
    fn end_action(&mut self, _tokens: &[u32], _action: &[f64]) {}

    /// Called at the start of every query (new action).
    fn reset(&mut self) {}

    /// Called when an episode starts.
    fn reset_episode(&mut self) {
        self.reset();
    }

    /// Does this drafter keep state across the actions of an episode (a trajectory window)?
    /// Such state must be moved per episode ([`Drafter::take_episode`]) when one drafter
    /// serves several episodes.
    fn has_episode_state(&self) -> bool {
        false
    }

    /// Moves the current episode's state out, leaving the drafter as after
    /// [`Drafter::reset_episode`]. `None`: the drafter keeps no episode state.
    fn take_episode(&mut self) -> Option<EpisodeState> {
        None
    }

    /// Puts back a state that [`Drafter::take_episode`] of a drafter built the same way
    /// returned, replacing the current episode. A state of another kind is an error.
    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        Err(state.foreign("this drafter keeps no episode state"))
    }
}

/// One plug-in's per-episode state (history, trajectory window, adaptive threshold), moved out
/// of the plug-in with `take_episode` and back with `restore_episode`, so that any instance of
/// the same plug-in can continue any episode. Opaque: only the plug-in that made it reads it.
pub struct EpisodeState(Box<dyn Any + Send>);

impl std::fmt::Debug for EpisodeState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EpisodeState(..)")
    }
}

impl EpisodeState {
    /// Wraps a plug-in's state.
    pub fn new<S: Any + Send>(state: S) -> Self {
        EpisodeState(Box::new(state))
    }

    /// The state as `S`, or an error naming `who` when it was made by another plug-in.
    pub fn downcast<S: Any>(self, who: &str) -> Result<S, BoxError> {
        self.0
            .downcast::<S>()
            .map(|b| *b)
            .map_err(|_| format!("{who}: the episode state was made by another plug-in").into())
    }

    fn foreign(&self, msg: &str) -> BoxError {
        format!("{msg}; cannot restore an episode state into it").into()
    }
}

/// What the verifier decides with, besides the draft and the target's references.
#[derive(Clone, Copy)]
pub struct VerifyContext<'a> {
    /// Action tokens decided so far in this action, root last (`g = committed.len()`).
    pub committed: &'a [u32],
    /// Tokens per action `H`.
    pub horizon: usize,
    /// The action codec (distances, action-token range, DoFs).
    pub codec: &'a dyn ActionCodec,
    /// Control step within the episode.
    pub step: usize,
    /// Round index within the action.
    pub round: usize,
}

impl VerifyContext<'_> {
    /// Tokens decided so far, `g`.
    pub fn decided(&self) -> usize {
        self.committed.len()
    }

    /// Draft tokens that can still be accepted: `H − g`.
    pub fn remaining(&self) -> usize {
        self.horizon.saturating_sub(self.committed.len())
    }
}

/// The verifier's input for one round.
#[derive(Clone, Copy)]
pub struct VerifyInput<'a> {
    /// The proposal (tree, source, draft log-probs).
    pub proposal: &'a Proposal,
    /// `target_next[n]`: the target's greedy token after node `n`; `None` when the verifier
    /// declined the target pass ([`Verifier::wants_target_pass`]).
    pub target_next: Option<&'a [u32]>,
    /// Target logits `[nodes, vocab]` when the target exposes them.
    pub logits: Option<&'a [f32]>,
    /// Everything else.
    pub ctx: VerifyContext<'a>,
}

impl<'a> VerifyInput<'a> {
    /// The draft tree.
    pub fn tree(&self) -> &'a DraftTree {
        &self.proposal.tree
    }
}

/// What follows the accepted draft prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Tail {
    /// The target's token at the first rejected position (first-rejection replacement; also the
    /// "bonus" token when the whole path was accepted).
    Correction(u32),
    /// The action already has `H` tokens.
    Complete,
    /// Tokens from a non-target predictor (e.g. KERV's Kalman filter) that complete the action.
    Filled(Vec<u32>),
    /// The whole action (`H` tokens), replacing every token decided so far, the accepted ones
    /// included. Only for reproducing reference implementations that rewrite the action (KERV's
    /// released code drops the root and shifts the accepted drafts one DoF left); every token of
    /// such an action counts as filled. Completes the action.
    Rewrite(Vec<u32>),
}

/// A verifier's decision: accept `accepted` draft tokens along path `path`, then apply `tail`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verdict {
    /// Index of the chosen root-to-leaf path, in [`DraftTree::leaves`] order.
    pub path: usize,
    /// Draft tokens accepted along that path (root excluded).
    pub accepted: usize,
    /// What completes this round.
    pub tail: Tail,
}

/// Decides how much of a draft to accept. Pure with respect to models: no sessions, no global
/// randomness. State (history, thresholds) is the verifier's own and is reset per episode; a
/// verifier with such state says so ([`Verifier::has_episode_state`]) and can hand it out and
/// take it back ([`Verifier::take_episode`], [`Verifier::restore_episode`]).
pub trait Verifier {
    /// Short name for reports.
    fn name(&self) -> &str;

    /// The decision for one round.
    fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict;

    /// Does this round need a target verification pass? Verifiers that can accept a proposal
    /// without one (HeiSD verify-skip) return `false`; they must then complete the action.
    fn wants_target_pass(&mut self, _proposal: &Proposal, _ctx: &VerifyContext<'_>) -> bool {
        true
    }

    /// True when the verifier reproduces the target's greedy output exactly.
    fn is_lossless(&self) -> bool {
        false
    }

    /// May this verifier's rounds follow a prefill-draft round (prefill drafting: the prefill
    /// pass may then decide several tokens, or the whole action, before the verifier's first
    /// round of the action)? Only a verifier whose decision depends on nothing but the tree,
    /// the target's tokens and the positions should say yes. Default: no.
    fn allows_prefill_drafts(&self) -> bool {
        false
    }

    /// Called before the first round of every action.
    fn begin_action(&mut self, _ctx: &VerifyContext<'_>) {}

    /// Called with the finished action's tokens (kinematic history).
    fn end_action(&mut self, _tokens: &[u32], _ctx: &VerifyContext<'_>) {}

    /// Called when an episode starts.
    fn reset_episode(&mut self) {}

    /// Does this verifier keep state across the actions of an episode (history, adaptive
    /// thresholds, step cadence)? Such state must be moved per episode
    /// ([`Verifier::take_episode`]) when one verifier serves several episodes.
    fn has_episode_state(&self) -> bool {
        false
    }

    /// Moves the current episode's state out, leaving the verifier as after
    /// [`Verifier::reset_episode`]. `None`: the verifier keeps no episode state.
    fn take_episode(&mut self) -> Option<EpisodeState> {
        None
    }

    /// Puts back a state that [`Verifier::take_episode`] of a verifier built the same way
    /// returned, replacing the current episode. A state of another kind is an error.
    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        Err(state.foreign("this verifier keeps no episode state"))
    }
}

/// The World-Aware Bias: a per-patch offset added to the visual patch embeddings before prefill.
pub trait WorldBias {
    /// Short name for reports.
    fn name(&self) -> &str;

    /// `w_t` of shape `[grid.0 * grid.1, width]`, or `None` for "no bias".
    fn bias(
        &mut self,
        obs: &Observation<'_>,
        grid: (usize, usize),
        width: usize,
    ) -> Result<Option<Vec<f32>>, BoxError>;
}

/// The plain target: no world bias.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoWorldBias;

impl WorldBias for NoWorldBias {
    fn name(&self) -> &str {
        "none"
    }
    fn bias(
        &mut self,
        _obs: &Observation<'_>,
        _grid: (usize, usize),
        _width: usize,
    ) -> Result<Option<Vec<f32>>, BoxError> {
        Ok(None)
    }
}

/// The "no drafter" type for autoregressive policies; it is never asked to propose.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoDrafter;

impl Drafter for NoDrafter {
    fn propose(&mut self, _ctx: &DraftContext<'_>, _out: &mut Proposal) -> Result<(), BoxError> {
        Ok(())
    }
}

macro_rules! forward_target {
    ($($ty:ty),*) => {$(
        impl<T: TargetModel + ?Sized> TargetModel for $ty {
            fn info(&self) -> TargetInfo { (**self).info() }
            fn encode_image(&mut self, obs: &Observation<'_>) -> Result<PatchEmbeddings, BoxError> {
                (**self).encode_image(obs)
            }
            fn prefill(&mut self, obs: &Observation<'_>, patches: &PatchEmbeddings) -> Result<u32, BoxError> {
                (**self).prefill(obs, patches)
            }
            fn score(&mut self, tree: &DraftTree, target_next: &mut Vec<u32>) -> Result<(), BoxError> {
                (**self).score(tree, target_next)
            }
            fn commit(&mut self, kept: &[NodeId]) -> Result<(), BoxError> { (**self).commit(kept) }
            fn supports_prefill_drafts(&self) -> bool { (**self).supports_prefill_drafts() }
            fn prefill_scoring(&mut self, obs: &Observation<'_>, patches: &PatchEmbeddings,
                tree: &DraftTree, target_next: &mut Vec<u32>) -> Result<(), BoxError> {
                (**self).prefill_scoring(obs, patches, tree, target_next)
            }
            fn hidden_rows(&self) -> Option<HiddenRows<'_>> { (**self).hidden_rows() }
            fn last_logits(&self) -> Option<&[f32]> { (**self).last_logits() }
            fn is_exact(&self) -> bool { (**self).is_exact() }
            fn reused_prefill_rows(&self) -> usize { (**self).reused_prefill_rows() }
            fn reset_episode(&mut self) { (**self).reset_episode() }
            fn has_episode_state(&self) -> bool { (**self).has_episode_state() }
            fn take_episode(&mut self) -> Option<EpisodeState> { (**self).take_episode() }
            fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
                (**self).restore_episode(state)
            }
        }
    )*};
}
forward_target!(&mut T, Box<T>);

macro_rules! forward_drafter {
    ($($ty:ty),*) => {$(
        impl<T: Drafter + ?Sized> Drafter for $ty {
            fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
                (**self).propose(ctx, out)
            }
            fn proposes_trees(&self) -> bool { (**self).proposes_trees() }
            fn vocab_size(&self) -> Option<usize> { (**self).vocab_size() }
            fn commit(&mut self, accepted: &[u32], tail: &[u32]) { (**self).commit(accepted, tail) }
            fn end_action(&mut self, tokens: &[u32], action: &[f64]) { (**self).end_action(tokens, action) }
            fn reset(&mut self) { (**self).reset() }
            fn reset_episode(&mut self) { (**self).reset_episode() }
            fn has_episode_state(&self) -> bool { (**self).has_episode_state() }
            fn take_episode(&mut self) -> Option<EpisodeState> { (**self).take_episode() }
            fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
                (**self).restore_episode(state)
            }
        }
    )*};
}
forward_drafter!(&mut T, Box<T>);

macro_rules! forward_verifier {
    ($($ty:ty),*) => {$(
        impl<T: Verifier + ?Sized> Verifier for $ty {
            fn name(&self) -> &str { (**self).name() }
            fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict { (**self).verify(input) }
            fn wants_target_pass(&mut self, proposal: &Proposal, ctx: &VerifyContext<'_>) -> bool {
                (**self).wants_target_pass(proposal, ctx)
            }
            fn is_lossless(&self) -> bool { (**self).is_lossless() }
            fn allows_prefill_drafts(&self) -> bool { (**self).allows_prefill_drafts() }
            fn begin_action(&mut self, ctx: &VerifyContext<'_>) { (**self).begin_action(ctx) }
            fn end_action(&mut self, tokens: &[u32], ctx: &VerifyContext<'_>) { (**self).end_action(tokens, ctx) }
            fn reset_episode(&mut self) { (**self).reset_episode() }
            fn has_episode_state(&self) -> bool { (**self).has_episode_state() }
            fn take_episode(&mut self) -> Option<EpisodeState> { (**self).take_episode() }
            fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
                (**self).restore_episode(state)
            }
        }
    )*};
}
forward_verifier!(&mut T, Box<T>);

macro_rules! forward_world_bias {
    ($($ty:ty),*) => {$(
        impl<T: WorldBias + ?Sized> WorldBias for $ty {
            fn name(&self) -> &str { (**self).name() }
            fn bias(&mut self, obs: &Observation<'_>, grid: (usize, usize), width: usize)
                -> Result<Option<Vec<f32>>, BoxError> {
                (**self).bias(obs, grid, width)
            }
        }
    )*};
}
forward_world_bias!(&mut T, Box<T>);

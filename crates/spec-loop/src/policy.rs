//! The generic speculative loop (Algorithm 1 of WA-SpecDec, chain and tree form) and the
//! autoregressive baseline through the same [`TargetModel`].
//!
//! ```text
//! V_t = encode_image(obs);  w_t = world_bias(obs);  first = prefill(V_t + w_t)
//! A = [first]
//! while |A| < H:
//!     draft  = propose(root = A.last, max_depth = H − |A|)      (root only when AR)
//!     refs   = score(draft)                    one target pass (unless verify-skip)
//!     v      = verify(draft, refs)             accepted prefix along a path + tail
//!     A     += accepted ++ tail                first-rejection replacement / bonus / fill
//!     if |A| < H: commit(root..last accepted)  KV keeps only the accepted path
//! return decode(A)
//! ```
//!
//! Every action has exactly `H` tokens (a hard stop, never an 8th token); every round commits at
//! least one token; the verdict of every verifier is validated before it is applied, so a buggy
//! plug-in yields an error, never a malformed action.

use std::time::{Duration, Instant};

use crate::codec::ActionCodec;
use crate::observation::{Observation, PatchEmbeddings};
use crate::shape::{AutoShape, RoundSample};
use crate::stats::{QueryStats, RoundMode, StageTimes, TokenSource};
use crate::traits::{
    DraftContext, Drafter, Proposal, ProposalSource, Tail, TargetModel, Verdict, Verifier,
    VerifyContext, VerifyInput, WorldBias,
};
use crate::tree::NodeId;
use crate::BoxError;

mod checks;
mod episode;
mod prefill_draft;
mod schedule;
pub use episode::Episode;
use schedule::EncodeFn;

/// Errors of one query. Every variant says which part failed and why.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// The target model failed.
    #[error("target model failed during {stage}: {source}")]
    Target {
        /// `encode_image`, `prefill`, `score` or `commit`.
        stage: &'static str,
        /// The target's error.
        #[source]
        source: BoxError,
    },
    /// The drafter failed.
    #[error("drafter failed: {0}")]
    Drafter(#[source] BoxError),
    /// The world bias failed or has the wrong shape.
    #[error("world bias failed: {0}")]
    WorldBias(#[source] BoxError),
    /// The drafter proposed something the target cannot score.
    #[error("invalid proposal: {0}")]
    InvalidProposal(String),
    /// The target returned malformed references.
    #[error("invalid target output: {0}")]
    InvalidTargetOutput(String),
    /// A verifier's verdict is inconsistent with its input.
    #[error("verifier `{name}` returned an invalid verdict: {reason}")]
    InvalidVerdict {
        /// Verifier name.
        name: String,
        /// What was inconsistent.
        reason: String,
    },
    /// The parts of a policy do not fit together.
    #[error("incompatible policy parts: {0}")]
    Incompatible(String),
    /// Decoding the action failed.
    #[error(transparent)]
    Codec(#[from] crate::codec::CodecError),
}

/// One decoded action.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionOutput {
    /// The `H` action tokens.
    pub tokens: Vec<u32>,
    /// Provenance of each token.
    pub sources: Vec<TokenSource>,
    /// The decoded continuous action.
    pub action: Vec<f64>,
    /// What it cost.
    pub stats: QueryStats,
}

/// A policy: target, optional drafter, verifier, world bias and codec, run by the generic loop.
///
/// Without a drafter every round is one autoregressive target step and the verifier is not
/// consulted: that is the AR baseline, through the same target and the same bookkeeping.
pub struct Policy<T, D, V, W> {
    target: T,
    drafter: Option<D>,
    verifier: V,
    world_bias: W,
    codec: Box<dyn ActionCodec>,
    vocab: usize,
    proposal: Proposal,
    target_next: Vec<u32>,
    path: Vec<NodeId>,
    tail_buf: Vec<u32>,
    /// The concurrent vision + world-bias schedule, when enabled.
    concurrent: Option<EncodeFn<T, W>>,
    /// The target's patch grid and width, from the latest query.
    patch_shape: Option<((usize, usize), usize)>,
    /// The adaptive draft shape, when enabled.
    shape: Option<AutoShape>,
    /// Prefill drafting (the previous action scored in the prefill pass), when enabled.
    prefill_draft: Option<prefill_draft::PrefillDraft>,
}

/// The state of the action being decoded.
struct ActionState {
    tokens: Vec<u32>,
    sources: Vec<TokenSource>,
    horizon: usize,
    step: usize,
    round: usize,
    /// An autoregressive round happened: the drafter has missed its rows, so the rest of the
    /// action is autoregressive too.
    ar_tail: bool,
}

impl ActionState {
    /// No token decided yet.
    fn empty(horizon: usize, step: usize) -> Self {
        ActionState {
            tokens: Vec::with_capacity(horizon),
            sources: Vec::with_capacity(horizon),
            horizon,
            step,
            round: 0,
            ar_tail: false,
        }
    }

    /// The prefill's first token decided.
    fn new(first: u32, horizon: usize, step: usize) -> Self {
        let mut a = Self::empty(horizon, step);
        a.tokens.push(first);
        a.sources.push(TokenSource::Target);
        a
    }
}

/// The stage times of one round.
#[derive(Default)]
struct RoundTimes {
    draft: Duration,
    score: Duration,
    verify: Duration,
    commit: Duration,
}

/// The time since `*clock`, moving `*clock` to now.
fn lap(clock: &mut Instant) -> Duration {
    let now = Instant::now();
    let d = now - *clock;
    *clock = now;
    d
}

fn add_bias(patches: &mut PatchEmbeddings, bias: Option<Vec<f32>>) -> Result<(), SpecError> {
    match bias {
        Some(b) => patches
            .add_bias(&b)
            .map_err(|e| SpecError::WorldBias(e.into())),
        None => Ok(()),
    }
}

impl<T, D, V, W> Policy<T, D, V, W>
where
    T: TargetModel,
    D: Drafter,
    V: Verifier,
    W: WorldBias,
{
    /// Assembles a policy, checking that the parts fit (vocabulary, tree capability, horizon).
    pub fn new(
        target: T,
        drafter: Option<D>,
        verifier: V,
        world_bias: W,
        codec: Box<dyn ActionCodec>,
    ) -> Result<Self, SpecError> {
        let info = target.info();
        if codec.tokens_per_action() == 0 {
            return Err(SpecError::Incompatible(
                "the action codec has zero tokens per action".into(),
            ));
        }
        if let Some(d) = &drafter {
            if let Some(v) = d.vocab_size() {
                if v != info.vocab_size {
                    return Err(SpecError::Incompatible(format!(
                        "drafter vocabulary has {v} entries, target {}",
                        info.vocab_size
                    )));
                }
            }
            if d.proposes_trees() && !info.supports_trees {
                return Err(SpecError::Incompatible(
                    "the drafter proposes trees but the target can only score chains".into(),
                ));
            }
        }
        Ok(Policy {
            target,
            drafter,
            verifier,
            world_bias,
            codec,
            vocab: info.vocab_size,
            proposal: Proposal::new(0),
            target_next: Vec::with_capacity(64),
            path: Vec::with_capacity(16),
            tail_buf: Vec::with_capacity(16),
            concurrent: None,
            patch_shape: None,
            shape: None,
            prefill_draft: None,
        })
    }

    /// The target.
    pub fn target(&self) -> &T {
        &self.target
    }

    /// The target, mutably.
    pub fn target_mut(&mut self) -> &mut T {
        &mut self.target
    }

    /// The verifier.
    pub fn verifier(&self) -> &V {
        &self.verifier
    }

    /// The drafter, if any.
    pub fn drafter(&self) -> Option<&D> {
        self.drafter.as_ref()
    }

    /// Replaces the drafter by `f(drafter)` (e.g. a wrapper that instruments it); a policy
    /// without one is left as it is. The replacement must draft for the same target.
    pub fn map_drafter(&mut self, f: impl FnOnce(D) -> D) {
        self.drafter = self.drafter.take().map(f);
    }

    /// The codec.
    pub fn codec(&self) -> &dyn ActionCodec {
        &*self.codec
    }

    /// Is this the autoregressive baseline (no drafter, no prefill drafting)?
    pub fn is_autoregressive(&self) -> bool {
        self.drafter.is_none() && self.prefill_draft.is_none()
    }

    /// Is decoding lossless (AR, or a lossless verifier and exact prefill drafts, over a target
    /// whose outputs are exactly its own)?
    pub fn is_lossless(&self) -> bool {
        let drafts_exact = self
            .prefill_draft
            .as_ref()
            .is_none_or(|p| p.tolerance == 0.0);
        let verifier_exact = self.drafter.is_none() || self.verifier.is_lossless();
        self.target.is_exact() && drafts_exact && verifier_exact
    }

    /// Starts a new episode: target, verifier and drafter state are cleared.
    pub fn reset_episode(&mut self) {
        if let Some(p) = &mut self.prefill_draft {
            p.memory = Default::default();
        }
        self.target.reset_episode();
        self.verifier.reset_episode();
        if let Some(d) = &mut self.drafter {
            d.reset_episode();
        }
    }

    /// Decodes one action for `obs`: encode (vision + world bias), prefill, draft/verify rounds
    /// until the action has `H` tokens, decode. Every stage's time lands in `stats.times`.
    pub fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, SpecError> {
        let t_start = Instant::now();
        let horizon = self.codec.tokens_per_action();
        let mut stats = QueryStats::default();
        stats.accepted_per_position.resize(horizon, 0);

        let patches = self.encode(obs, &mut stats.times)?;
        let mut action = match self.prefill_drafted(obs, &patches, horizon, &mut stats)? {
            Some(action) => action,
            None => ActionState::new(self.prefill(obs, &patches, &mut stats)?, horizon, obs.step),
        };
        self.begin_action(&action);
        while action.tokens.len() < horizon {
            self.round(obs, &patches, &mut action, &mut stats)?;
        }
        let out = self.finish(action, stats, t_start)?;
        self.remember_for_prefill_draft(&out.tokens);
        Ok(out)
    }

    /// Stages `vision` and `world_bias`: the patch embeddings with the world bias added. With
    /// the concurrent schedule ([`Policy::set_concurrent_world_bias`]) the world bias runs on a
    /// second thread while the vision encoder runs, and `world_bias` is the time the query
    /// waits for it after the vision encoder.
    fn encode(
        &mut self,
        obs: &Observation<'_>,
        times: &mut StageTimes,
    ) -> Result<PatchEmbeddings, SpecError> {
        let target_err = |source| SpecError::Target {
            stage: "encode_image",
            source,
        };
        let t0 = Instant::now();
        let (mut patches, bias) = match (self.concurrent, self.patch_shape) {
            (Some(run), Some((grid, width))) => {
                let (patches, vision, bias) =
                    run(&mut self.target, &mut self.world_bias, obs, grid, width);
                let mut patches = patches.map_err(target_err)?;
                times.vision = vision;
                let mut bias = bias.map_err(SpecError::WorldBias)?;
                if (patches.grid, patches.width) != (grid, width) {
                    // The target changed its patch shape: compute the bias again for it.
                    bias = self
                        .world_bias
                        .bias(obs, patches.grid, patches.width)
                        .map_err(SpecError::WorldBias)?;
                }
                self.patch_shape = Some((patches.grid, patches.width));
                add_bias(&mut patches, bias)?;
                times.world_bias = t0.elapsed().saturating_sub(vision);
                return Ok(patches);
            }
            _ => {
                let patches = self.target.encode_image(obs).map_err(target_err)?;
                times.vision = t0.elapsed();
                let bias = self
                    .world_bias
                    .bias(obs, patches.grid, patches.width)
                    .map_err(SpecError::WorldBias)?;
                (patches, bias)
            }
        };
        self.patch_shape = Some((patches.grid, patches.width));
        add_bias(&mut patches, bias)?;
        times.world_bias = t0.elapsed().saturating_sub(times.vision);
        Ok(patches)
    }

    /// Stage `prefill`: the target's first greedy token.
    fn prefill(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
        stats: &mut QueryStats,
    ) -> Result<u32, SpecError> {
        let t0 = Instant::now();
        let first = self
            .target
            .prefill(obs, patches)
            .map_err(|source| SpecError::Target {
                stage: "prefill",
                source,
            })?;
        stats.times.prefill = t0.elapsed();
        stats.target_passes = 1;
        stats.reused_prefill_rows = self.target.reused_prefill_rows() as u32;
        self.check_token(first, "prefill")?;
        Ok(first)
    }

    /// Resets the drafter for a new action and tells the verifier and the adaptive shape.
    fn begin_action(&mut self, a: &ActionState) {
        if let Some(d) = &mut self.drafter {
            d.reset();
            let ctx = VerifyContext {
                committed: &a.tokens,
                horizon: a.horizon,
                codec: &*self.codec,
                step: a.step,
                round: 0,
            };
            self.verifier.begin_action(&ctx);
        }
        if let Some(s) = &mut self.shape {
            s.begin_action();
        }
    }

    /// One round: draft (unless autoregressive), one target pass (unless the verifier skips
    /// it), verify, apply the verdict, commit the accepted path.
    fn round(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
        a: &mut ActionState,
        stats: &mut QueryStats,
    ) -> Result<(), SpecError> {
        let decided = a.tokens.len();
        let remaining = a.horizon - decided;
        let root = *a.tokens.last().expect("at least the first token");
        self.proposal.reset(root);
        // The adaptive shape's chain length; 0 = autoregressive for the rest of the action.
        let limit = match &self.shape {
            Some(s) if !a.ar_tail => s.gamma(decided),
            Some(_) => 0,
            None => remaining,
        };
        let mut clock = Instant::now();
        let mut spent = RoundTimes::default();
        // Without a drafter model, prefill drafting keeps drafting from the previous action.
        let from_previous = self.drafter.is_none() && self.draft_from_previous(a, stats)?;
        let autoregressive = !from_previous && (self.drafter.is_none() || limit == 0);
        a.ar_tail |= autoregressive;
        if !autoregressive {
            if !from_previous {
                self.draft(obs, patches, a, limit.min(remaining), stats)?;
            }
            spent.draft = lap(&mut clock);
        }
        let ctx = VerifyContext {
            committed: &a.tokens,
            horizon: a.horizon,
            codec: &*self.codec,
            step: a.step,
            round: a.round,
        };
        let with_target = autoregressive
            || from_previous
            || self.verifier.wants_target_pass(&self.proposal, &ctx);
        if with_target {
            self.target
                .score(&self.proposal.tree, &mut self.target_next)
                .map_err(|source| SpecError::Target {
                    stage: "score",
                    source,
                })?;
            stats.target_passes += 1;
            spent.score = lap(&mut clock);
            self.check_target_next()?;
        } else {
            stats.skipped_rounds += 1;
        }
        let verdict = if autoregressive {
            Verdict {
                path: 0,
                accepted: 0,
                tail: Tail::Correction(self.target_next[0]),
            }
        } else if from_previous {
            self.judge_previous_action(&a.tokens, a.horizon)
        } else {
            let input = VerifyInput {
                proposal: &self.proposal,
                target_next: with_target.then_some(self.target_next.as_slice()),
                logits: if with_target {
                    self.target.last_logits()
                } else {
                    None
                },
                ctx,
            };
            self.verifier.verify(&input)
        };
        spent.verify = lap(&mut clock);
        let drafted = self.proposal.tree.draft_len();
        let accepted = self.apply(&verdict, a, stats, autoregressive, with_target)?;
        if a.tokens.len() < a.horizon {
            self.target
                .commit(&self.path)
                .map_err(|source| SpecError::Target {
                    stage: "commit",
                    source,
                })?;
            if let Some(d) = &mut self.drafter {
                let start = a.tokens.len() - self.tail_buf.len() - accepted;
                d.commit(&a.tokens[start..start + accepted], &self.tail_buf);
            }
            spent.commit = lap(&mut clock);
        }
        stats.times.draft += spent.draft;
        stats.times.score += spent.score;
        stats.times.verify += spent.verify;
        stats.times.commit += spent.commit;
        if let Some(s) = &mut self.shape {
            s.observe(RoundSample {
                decided,
                first: a.round == 0,
                drafted,
                accepted,
                draft: spent.draft.as_secs_f64(),
                score: spent.score.as_secs_f64(),
                rest: (spent.verify + spent.commit).as_secs_f64(),
            });
        }
        a.round += 1;
        Ok(())
    }

    /// Stage `draft`: the drafter's proposal of at most `max_depth` tokens, validated.
    fn draft(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
        a: &ActionState,
        max_depth: usize,
        stats: &mut QueryStats,
    ) -> Result<(), SpecError> {
        let Some(drafter) = &mut self.drafter else {
            return Ok(());
        };
        let root = self.proposal.tree.root();
        let ctx = DraftContext {
            root,
            committed: &a.tokens,
            max_depth,
            hidden: self.target.hidden_rows(),
            observation: obs,
            patches,
            round: a.round,
        };
        drafter
            .propose(&ctx, &mut self.proposal)
            .map_err(SpecError::Drafter)?;
        stats.drafter_calls += 1;
        stats.drafter_passes += self.proposal.passes;
        self.check_proposal(root, max_depth)?;
        stats.draft_tokens += self.proposal.tree.draft_len() as u32;
        Ok(())
    }

    /// Applies a validated verdict: appends the accepted path and the tail, counts the round.
    /// Returns the number of accepted draft tokens; `self.path` holds the path to commit.
    fn apply(
        &mut self,
        verdict: &Verdict,
        a: &mut ActionState,
        stats: &mut QueryStats,
        autoregressive: bool,
        with_target: bool,
    ) -> Result<usize, SpecError> {
        let last = self.check_verdict(verdict, a.tokens.len(), a.horizon, with_target)?;
        self.proposal.tree.path_to(last, &mut self.path);
        let accepted = verdict.accepted;
        for &n in &self.path[1..] {
            a.tokens.push(self.proposal.tree.token(n));
            a.sources.push(TokenSource::Draft);
        }
        for d in 0..accepted {
            stats.accepted_per_position[d] += 1;
        }
        stats.accepted_per_round.push(accepted as u32);
        stats.similarity_per_round.push(self.proposal.similarity);
        stats.rounds += 1;
        self.tail_buf.clear();
        let mode = match &verdict.tail {
            Tail::Correction(t) => {
                a.tokens.push(*t);
                a.sources.push(TokenSource::Target);
                self.tail_buf.push(*t);
                None
            }
            Tail::Complete => None,
            Tail::Filled(fill) => {
                a.tokens.extend_from_slice(fill);
                a.sources
                    .extend(std::iter::repeat_n(TokenSource::Filled, fill.len()));
                stats.filled_tokens += fill.len() as u32;
                self.tail_buf.extend_from_slice(fill);
                Some(RoundMode::Filled)
            }
            Tail::Rewrite(action) => {
                a.tokens.clear();
                a.sources.clear();
                a.tokens.extend_from_slice(action);
                a.sources.resize(action.len(), TokenSource::Filled);
                stats.filled_tokens += action.len() as u32;
                Some(RoundMode::Filled)
            }
        };
        stats.modes.push(mode.unwrap_or(if autoregressive {
            RoundMode::Autoregressive
        } else if !with_target {
            RoundMode::Skipped
        } else if self.proposal.source == ProposalSource::Retrieval {
            RoundMode::Retrieval
        } else if self.proposal.source == ProposalSource::PreviousAction {
            RoundMode::PreviousAction
        } else {
            RoundMode::Drafter
        }));
        Ok(accepted)
    }

    /// Stage `decode`, the end-of-action hooks, and the total time.
    fn finish(
        &mut self,
        a: ActionState,
        mut stats: QueryStats,
        t_start: Instant,
    ) -> Result<ActionOutput, SpecError> {
        let td = Instant::now();
        let action = self.codec.decode(&a.tokens)?;
        stats.times.decode = td.elapsed();
        if let Some(d) = &mut self.drafter {
            d.end_action(&a.tokens, &action);
            let ctx = VerifyContext {
                committed: &a.tokens,
                horizon: a.horizon,
                codec: &*self.codec,
                step: a.step,
                round: a.round,
            };
            self.verifier.end_action(&a.tokens, &ctx);
        }
        stats.times.total = t_start.elapsed();
        Ok(ActionOutput {
            tokens: a.tokens,
            sources: a.sources,
            action,
            stats,
        })
    }
}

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

use std::time::Instant;

use crate::codec::ActionCodec;
use crate::observation::Observation;
use crate::stats::{QueryStats, RoundMode, TokenSource};
use crate::traits::{
    DraftContext, Drafter, Proposal, ProposalSource, Tail, TargetModel, Verdict, Verifier,
    VerifyContext, VerifyInput, WorldBias,
};
use crate::tree::NodeId;
use crate::BoxError;

mod episode;
pub use episode::Episode;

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

    /// The codec.
    pub fn codec(&self) -> &dyn ActionCodec {
        &*self.codec
    }

    /// Is this the autoregressive baseline (no drafter)?
    pub fn is_autoregressive(&self) -> bool {
        self.drafter.is_none()
    }

    /// Is decoding lossless (AR, or a lossless verifier)?
    pub fn is_lossless(&self) -> bool {
        self.drafter.is_none() || self.verifier.is_lossless()
    }

    /// Starts a new episode: verifier and drafter state are cleared.
    pub fn reset_episode(&mut self) {
        self.verifier.reset_episode();
        if let Some(d) = &mut self.drafter {
            d.reset_episode();
        }
    }

    /// Decodes one action for `obs`.
    pub fn act(&mut self, obs: &Observation<'_>) -> Result<ActionOutput, SpecError> {
        let t_start = Instant::now();
        let horizon = self.codec.tokens_per_action();
        let mut stats = QueryStats::default();
        stats.accepted_per_position.resize(horizon, 0);

        let t0 = Instant::now();
        let mut patches = self
            .target
            .encode_image(obs)
            .map_err(|source| SpecError::Target {
                stage: "encode_image",
                source,
            })?;
        let t1 = Instant::now();
        stats.times.vision = t1 - t0;
        let bias = self
            .world_bias
            .bias(obs, patches.grid, patches.width)
            .map_err(SpecError::WorldBias)?;
        if let Some(b) = bias {
            patches
                .add_bias(&b)
                .map_err(|e| SpecError::WorldBias(e.into()))?;
        }
        let t2 = Instant::now();
        stats.times.world_bias = t2 - t1;
        let first = self
            .target
            .prefill(obs, &patches)
            .map_err(|source| SpecError::Target {
                stage: "prefill",
                source,
            })?;
        let t3 = Instant::now();
        stats.times.prefill = t3 - t2;
        stats.target_passes = 1;
        self.check_token(first, "prefill")?;

        let mut tokens = Vec::with_capacity(horizon);
        let mut sources = Vec::with_capacity(horizon);
        tokens.push(first);
        sources.push(TokenSource::Target);
        if let Some(d) = &mut self.drafter {
            d.reset();
        }
        let step = obs.step;
        if self.drafter.is_some() {
            let ctx = VerifyContext {
                committed: &tokens,
                horizon,
                codec: &*self.codec,
                step,
                round: 0,
            };
            self.verifier.begin_action(&ctx);
        }

        let mut round = 0usize;
        while tokens.len() < horizon {
            let remaining = horizon - tokens.len();
            let root = *tokens.last().expect("at least the first token");
            self.proposal.reset(root);
            let mut ts = Instant::now();

            // Draft.
            if let Some(drafter) = &mut self.drafter {
                let ctx = DraftContext {
                    root,
                    committed: &tokens,
                    max_depth: remaining,
                    hidden: self.target.hidden_rows(),
                    observation: obs,
                    patches: &patches,
                    round,
                };
                drafter
                    .propose(&ctx, &mut self.proposal)
                    .map_err(SpecError::Drafter)?;
                stats.drafter_calls += 1;
                stats.drafter_passes += self.proposal.passes;
                let te = Instant::now();
                stats.times.draft += te - ts;
                ts = te;
                self.check_proposal(root, remaining)?;
                stats.draft_tokens += self.proposal.tree.draft_len() as u32;
            }

            // Target pass (unless the verifier skips it).
            let autoregressive = self.drafter.is_none();
            let ctx = VerifyContext {
                committed: &tokens,
                horizon,
                codec: &*self.codec,
                step,
                round,
            };
            let with_target =
                autoregressive || self.verifier.wants_target_pass(&self.proposal, &ctx);
            if with_target {
                self.target
                    .score(&self.proposal.tree, &mut self.target_next)
                    .map_err(|source| SpecError::Target {
                        stage: "score",
                        source,
                    })?;
                stats.target_passes += 1;
                let te = Instant::now();
                stats.times.score += te - ts;
                ts = te;
                self.check_target_next()?;
            } else {
                stats.skipped_rounds += 1;
            }

            // Verify.
            let verdict = if autoregressive {
                Verdict {
                    path: 0,
                    accepted: 0,
                    tail: Tail::Correction(self.target_next[0]),
                }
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
            let te = Instant::now();
            stats.times.verify += te - ts;
            ts = te;

            // Apply.
            let last = self.check_verdict(&verdict, tokens.len(), horizon, with_target)?;
            self.proposal.tree.path_to(last, &mut self.path);
            let accepted = verdict.accepted;
            for &n in &self.path[1..] {
                tokens.push(self.proposal.tree.token(n));
                sources.push(TokenSource::Draft);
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
                    tokens.push(*t);
                    sources.push(TokenSource::Target);
                    self.tail_buf.push(*t);
                    None
                }
                Tail::Complete => None,
                Tail::Filled(fill) => {
                    tokens.extend_from_slice(fill);
                    sources.extend(std::iter::repeat_n(TokenSource::Filled, fill.len()));
                    stats.filled_tokens += fill.len() as u32;
                    self.tail_buf.extend_from_slice(fill);
                    Some(RoundMode::Filled)
                }
                Tail::Rewrite(action) => {
                    tokens.clear();
                    sources.clear();
                    tokens.extend_from_slice(action);
                    sources.resize(action.len(), TokenSource::Filled);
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
            } else {
                RoundMode::Drafter
            }));

            if tokens.len() < horizon {
                self.target
                    .commit(&self.path)
                    .map_err(|source| SpecError::Target {
                        stage: "commit",
                        source,
                    })?;
                if let Some(d) = &mut self.drafter {
                    let start = tokens.len() - self.tail_buf.len() - accepted;
                    d.commit(&tokens[start..start + accepted], &self.tail_buf);
                }
                stats.times.commit += Instant::now() - ts;
            }
            round += 1;
        }

        let td = Instant::now();
        let action = self.codec.decode(&tokens)?;
        stats.times.decode = Instant::now() - td;
        if let Some(d) = &mut self.drafter {
            d.end_action(&tokens, &action);
            let ctx = VerifyContext {
                committed: &tokens,
                horizon,
                codec: &*self.codec,
                step,
                round,
            };
            self.verifier.end_action(&tokens, &ctx);
        }
        stats.times.total = t_start.elapsed();
        Ok(ActionOutput {
            tokens,
            sources,
            action,
            stats,
        })
    }

    fn check_token(&self, t: u32, what: &str) -> Result<(), SpecError> {
        if (t as usize) < self.vocab {
            Ok(())
        } else {
            Err(SpecError::InvalidTargetOutput(format!(
                "{what} token {t} is outside the vocabulary ({})",
                self.vocab
            )))
        }
    }

    fn check_proposal(&mut self, root: u32, remaining: usize) -> Result<(), SpecError> {
        let tree = &mut self.proposal.tree;
        if tree.root() != root {
            return Err(SpecError::InvalidProposal(format!(
                "the tree's root is {} but the last decided token is {root}",
                tree.root()
            )));
        }
        // A drafter may look further ahead than the action allows; deeper nodes are useless.
        tree.truncate_depth(remaining);
        if let Some(&bad) = tree.tokens().iter().find(|&&t| t as usize >= self.vocab) {
            return Err(SpecError::InvalidProposal(format!(
                "draft token {bad} is outside the target vocabulary ({})",
                self.vocab
            )));
        }
        if !self.target.info().supports_trees && !tree.is_chain() {
            return Err(SpecError::InvalidProposal(
                "a branching tree was proposed but the target only scores chains".into(),
            ));
        }
        Ok(())
    }

    fn check_target_next(&self) -> Result<(), SpecError> {
        let n = self.proposal.tree.len();
        if self.target_next.len() != n {
            return Err(SpecError::InvalidTargetOutput(format!(
                "{} reference tokens for {n} tree nodes",
                self.target_next.len()
            )));
        }
        if let Some(&bad) = self.target_next.iter().find(|&&t| t as usize >= self.vocab) {
            return Err(SpecError::InvalidTargetOutput(format!(
                "reference token {bad} is outside the vocabulary ({})",
                self.vocab
            )));
        }
        Ok(())
    }

    /// Validates a verdict; returns the deepest accepted node.
    fn check_verdict(
        &self,
        v: &Verdict,
        decided: usize,
        horizon: usize,
        with_target: bool,
    ) -> Result<NodeId, SpecError> {
        let bad = |reason: String| SpecError::InvalidVerdict {
            name: self.verifier.name().to_string(),
            reason,
        };
        let tree = &self.proposal.tree;
        let leaf = tree
            .leaves()
            .nth(v.path)
            .ok_or_else(|| bad(format!("path {} of {}", v.path, tree.num_leaves())))?;
        if v.accepted > tree.depth(leaf) {
            return Err(bad(format!(
                "{} accepted tokens on a path of depth {}",
                v.accepted,
                tree.depth(leaf)
            )));
        }
        let after = decided + v.accepted;
        let total = match &v.tail {
            Tail::Correction(t) => {
                if *t as usize >= self.vocab {
                    return Err(bad(format!("correction token {t} outside the vocabulary")));
                }
                after + 1
            }
            Tail::Complete => after,
            Tail::Filled(f) => {
                if let Some(&t) = f.iter().find(|&&t| t as usize >= self.vocab) {
                    return Err(bad(format!("filled token {t} outside the vocabulary")));
                }
                after + f.len()
            }
            Tail::Rewrite(a) => {
                if let Some(&t) = a.iter().find(|&&t| t as usize >= self.vocab) {
                    return Err(bad(format!("rewritten token {t} outside the vocabulary")));
                }
                a.len()
            }
        };
        match &v.tail {
            Tail::Correction(_) if total > horizon => {
                return Err(bad(format!("{total} tokens exceed the horizon {horizon}")))
            }
            Tail::Complete | Tail::Filled(_) | Tail::Rewrite(_) if total != horizon => {
                return Err(bad(format!(
                    "{:?} leaves the action at {total} of {horizon} tokens",
                    v.tail
                )))
            }
            _ => {}
        }
        if !with_target && total != horizon {
            return Err(bad(
                "a round without a target pass must complete the action".into(),
            ));
        }
        Ok(tree.ancestor_at_depth(leaf, v.accepted))
    }
}

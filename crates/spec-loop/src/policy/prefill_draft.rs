//! Prefill drafting (opt-in; `docs/specs/verifiers.md` §4): the episode's previous action, as a
//! draft of this action's first `H − 1` tokens, is scored in the prefill pass itself.
//!
//! Consecutive control steps of a robot episode mostly repeat or nudge the previous action, so
//! its tokens are a free draft that is available *before* the prefill, the one pass every
//! action pays for. Appending the draft's rows to the prompt costs little on a decoder whose
//! pass cost is mostly per pass, and every accepted token saves a whole decode step.
//!
//! Previous-action drafts are judged by their own rule, not the policy's verifier: the longest
//! prefix whose tokens are each within `tolerance` of the target's (codec distance; 0, the
//! default, is exact matching: lossless, the output is AR's token for token). A tolerance is a
//! dead band around the previous command, not an unbiased guess as a drafter's proposal is: the
//! action can lag the target's by up to the tolerance for as long as the target's drifts (at 10
//! bins it solved 9 of 20 validation episodes against AR's 12, not significant:
//! `docs/results/prefill-draft.md`). The target's token
//! after the accepted prefix replaces the first rejected one, and the rest of the action is
//! decoded as usual by the drafter model with the policy's verifier; without one, each later
//! round drafts the previous action's tokens after the ones decided so far (one pass scores
//! them all), so an isolated disagreement costs one pass, not the rest of the action in AR
//! steps. The first action of an episode has no draft and runs a plain prefill.

use std::time::Instant;

use super::{ActionState, Policy, SpecError};
use crate::observation::{Observation, PatchEmbeddings};
use crate::stats::{QueryStats, RoundMode, TokenSource};
use crate::traits::{Drafter, ProposalSource, Tail, TargetModel, Verdict, Verifier, WorldBias};

/// Weight of the latest round in the acceptance average.
const ACCEPTANCE_WEIGHT: f64 = 0.3;
/// Below this many accepted tokens per previous-action round (on average) drafting rests: a
/// rejected draft costs its rows and a KV gather while only accepted tokens save decode steps, so
/// drafts that keep failing are slower than AR (chosen on the benches of
/// `docs/results/prefill-draft.md`, not derived from measured costs).
const REST_BELOW: f64 = 0.25;
/// While resting, every this many actions drafts again to measure whether it pays again.
const PROBE_EVERY: u32 = 8;

/// Prefill drafting: its tolerance, the current episode's memory, and whether the action being
/// decoded drafts.
#[derive(Debug, Default, Clone)]
pub(super) struct PrefillDraft {
    /// Codec distance within which a draft token is accepted (0: exact).
    pub(super) tolerance: f64,
    pub(super) memory: DraftMemory,
    active: bool,
}

/// What prefill drafting remembers across an episode's actions (episode state): the previous
/// action, and an average of the draft tokens accepted per previous-action round, which rests
/// drafting while it does not pay (deterministic: counts, never times).
#[derive(Debug, Clone)]
pub(super) struct DraftMemory {
    pub(super) previous: Option<Vec<u32>>,
    acceptance: f64,
    resting_for: u32,
}

impl Default for DraftMemory {
    fn default() -> Self {
        DraftMemory {
            previous: None,
            acceptance: 1.0,
            resting_for: 0,
        }
    }
}

impl DraftMemory {
    /// Does the next action draft? Counts the actions rested.
    fn draft_next(&mut self) -> bool {
        if self.previous.is_none() {
            return false;
        }
        if self.acceptance >= REST_BELOW || self.resting_for + 1 >= PROBE_EVERY {
            self.resting_for = 0;
            return true;
        }
        self.resting_for += 1;
        false
    }

    fn observe(&mut self, accepted: usize) {
        self.acceptance += ACCEPTANCE_WEIGHT * (accepted as f64 - self.acceptance);
    }
}

impl<T, D, V, W> Policy<T, D, V, W>
where
    T: TargetModel,
    D: Drafter,
    V: Verifier,
    W: WorldBias,
{
    /// Turns prefill drafting on (`Some(tolerance)`: codec distance within which a draft token
    /// is accepted, 0 = exact, lossless) or off (`None`). Needs a target that scores drafts in
    /// its prefill ([`TargetModel::supports_prefill_drafts`]; an ONNX target with prefill reuse
    /// does not) and a verifier whose rounds may follow one
    /// ([`Verifier::allows_prefill_drafts`]: exact, rho).
    pub fn set_prefill_draft(&mut self, tolerance: Option<f64>) -> Result<(), SpecError> {
        let Some(tolerance) = tolerance else {
            self.prefill_draft = None;
            return Ok(());
        };
        if !(tolerance.is_finite() && tolerance >= 0.0) {
            return Err(SpecError::Incompatible(format!(
                "the prefill-draft tolerance must be a finite number >= 0, got {tolerance}"
            )));
        }
        if !self.target.supports_prefill_drafts() {
            return Err(SpecError::Incompatible(
                "prefill drafting needs a target that scores drafts in its prefill (not one \
                 with prefill reuse)"
                    .into(),
            ));
        }
        if !self.verifier.allows_prefill_drafts() {
            return Err(SpecError::Incompatible(format!(
                "prefill drafting needs a verifier whose rounds may follow it (exact, rho), not \
                 `{}`",
                self.verifier.name()
            )));
        }
        self.prefill_draft = Some(PrefillDraft {
            tolerance,
            ..PrefillDraft::default()
        });
        Ok(())
    }

    /// Is prefill drafting on?
    pub fn prefill_draft(&self) -> bool {
        self.prefill_draft.is_some()
    }

    /// Stage `prefill` with the previous action as a draft: one pass, one verdict. `None` when
    /// there is no draft (drafting off, or the episode's first action) or the target cannot
    /// score one now; the caller then runs a plain prefill.
    pub(super) fn prefill_drafted(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
        horizon: usize,
        stats: &mut QueryStats,
    ) -> Result<Option<ActionState>, SpecError> {
        let supported = self.target.supports_prefill_drafts();
        let Some(pd) = &mut self.prefill_draft else {
            return Ok(None);
        };
        pd.active = supported && pd.memory.draft_next();
        let previous = match &pd.memory.previous {
            Some(p) if pd.active && p.len() == horizon => p,
            _ => {
                pd.active = false;
                return Ok(None);
            }
        };
        let t0 = Instant::now();
        // The root stands for the prompt's end (its token is never fed); H − 1 draft tokens:
        // the target's token after the last of them completes the action.
        self.proposal.reset(0);
        let mut parent = 0;
        for &tok in &previous[..horizon - 1] {
            parent = self
                .proposal
                .tree
                .push(parent, tok)
                .map_err(|e| SpecError::InvalidProposal(e.to_string()))?;
        }
        self.proposal.source = ProposalSource::PreviousAction;
        self.check_proposal(0, horizon)?;
        self.target
            .prefill_scoring(obs, patches, &self.proposal.tree, &mut self.target_next)
            .map_err(|source| SpecError::Target {
                stage: "prefill",
                source,
            })?;
        stats.target_passes = 1;
        stats.draft_tokens += self.proposal.tree.draft_len() as u32;
        self.check_target_next()?;
        let mut action = ActionState::empty(horizon, obs.step);
        let verdict = self.judge_previous_action(&[], horizon);
        let last = self.check_verdict(&verdict, 0, horizon, true)?;
        self.proposal.tree.path_to(last, &mut self.path);
        for &n in &self.path[1..] {
            action.tokens.push(self.proposal.tree.token(n));
            action.sources.push(TokenSource::Draft);
        }
        if let Tail::Correction(t) = verdict.tail {
            action.tokens.push(t);
            action.sources.push(TokenSource::Target);
        }
        for d in 0..verdict.accepted {
            stats.accepted_per_position[d] += 1;
        }
        stats.accepted_per_round.push(verdict.accepted as u32);
        stats.similarity_per_round.push(None);
        stats.modes.push(RoundMode::PrefillDraft);
        stats.rounds += 1;
        if action.tokens.len() < horizon {
            self.target
                .commit(&self.path)
                .map_err(|source| SpecError::Target {
                    stage: "commit",
                    source,
                })?;
        }
        stats.times.prefill = t0.elapsed();
        Ok(Some(action))
    }

    /// A later round's draft without a drafter model: the previous action's tokens after the
    /// ones decided so far, as a chain into `self.proposal` (the target's token after its last
    /// completes the action). `false` (nothing proposed: an AR step) when drafting is off or
    /// resting for this action, the episode has no previous action, or one token is left.
    pub(super) fn draft_from_previous(
        &mut self,
        a: &ActionState,
        stats: &mut QueryStats,
    ) -> Result<bool, SpecError> {
        let Some(previous) = self
            .prefill_draft
            .as_ref()
            .filter(|p| p.active)
            .and_then(|p| p.memory.previous.as_ref())
        else {
            return Ok(false);
        };
        let decided = a.tokens.len();
        if previous.len() != a.horizon || decided + 1 >= a.horizon {
            return Ok(false);
        }
        let mut parent = 0;
        for &tok in &previous[decided..a.horizon - 1] {
            parent = self
                .proposal
                .tree
                .push(parent, tok)
                .map_err(|e| SpecError::InvalidProposal(e.to_string()))?;
        }
        self.proposal.source = ProposalSource::PreviousAction;
        let root = self.proposal.tree.root();
        self.check_proposal(root, a.horizon - decided)?;
        stats.draft_tokens += self.proposal.tree.draft_len() as u32;
        Ok(true)
    }

    /// The verdict on a previous-action chain in `self.proposal` scored into
    /// `self.target_next`, after the `decided` tokens: the longest prefix whose tokens are each
    /// within the tolerance of the target's, then the target's token after it (or nothing, when
    /// that completes the action).
    pub(super) fn judge_previous_action(&mut self, decided: &[u32], horizon: usize) -> Verdict {
        let tolerance = self.prefill_draft.as_ref().map_or(0.0, |p| p.tolerance);
        let tree = &self.proposal.tree;
        let mut prefix = decided.to_vec();
        let mut accepted = 0;
        // A chain: node k + 1 follows node k, whose target token is target_next[k].
        for k in 0..tree.len() - 1 {
            let (draft, target) = (tree.token(k + 1), self.target_next[k]);
            let ok = match self.codec.distance(&prefix, draft, target) {
                Some(d) => d <= tolerance,
                None => draft == target,
            };
            if !ok {
                break;
            }
            prefix.push(draft);
            accepted += 1;
        }
        if let Some(p) = &mut self.prefill_draft {
            p.memory.observe(accepted);
        }
        let tail = if prefix.len() == horizon {
            Tail::Complete
        } else {
            Tail::Correction(self.target_next[accepted])
        };
        Verdict {
            path: 0,
            accepted,
            tail,
        }
    }

    /// Remembers a finished action as the next action's prefill draft.
    pub(super) fn remember_for_prefill_draft(&mut self, tokens: &[u32]) {
        if let Some(p) = &mut self.prefill_draft {
            p.memory.previous = Some(tokens.to_vec());
        }
    }
}

//! Per-query statistics, counted from values already on the host.
//!
//! Conventions follow vLLM / EAGLE: a *round* is one verification; *mean accepted length* is
//! `1 + accepted / rounds` (the target's own token per round counted), so autoregressive decoding
//! has 1.0. Target passes include the prefill, so `target_passes == 1 + rounds - skipped_rounds`.

use std::time::Duration;

/// How a round was resolved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RoundMode {
    /// Autoregressive step (no draft).
    Autoregressive,
    /// Drafter proposal verified by the target.
    Drafter,
    /// Retrieval proposal verified by the target.
    Retrieval,
    /// Proposal accepted without a target pass (verify-skip).
    Skipped,
    /// Verified prefix completed by a non-target predictor (e.g. Kalman fill).
    Filled,
    /// A prefill draft (the episode's previous action) scored in the prefill pass itself.
    PrefillDraft,
    /// The rest of the previous action after the tokens decided so far, as a chain (prefill
    /// drafting without a drafter model).
    PreviousAction,
}

/// Where each token of the action came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenSource {
    /// The target's own greedy token (prefill, correction or bonus).
    Target,
    /// An accepted draft token.
    Draft,
    /// A filled token (non-target predictor).
    Filled,
}

/// Wall time per stage of one query.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Vision encoder.
    pub vision: Duration,
    /// World-bias computation and addition.
    pub world_bias: Duration,
    /// Target prefill.
    pub prefill: Duration,
    /// Drafter proposals.
    pub draft: Duration,
    /// Target verification passes.
    pub score: Duration,
    /// Verifier decisions.
    pub verify: Duration,
    /// Cache commits.
    pub commit: Duration,
    /// Action decoding.
    pub decode: Duration,
    /// The whole query.
    pub total: Duration,
}

impl StageTimes {
    /// Time not attributed to a stage: the loop's own bookkeeping.
    pub fn glue(&self) -> Duration {
        let staged = self.vision
            + self.world_bias
            + self.prefill
            + self.draft
            + self.score
            + self.verify
            + self.commit
            + self.decode;
        self.total.saturating_sub(staged)
    }

    /// Adds another query's times (for aggregates).
    pub fn add(&mut self, o: &StageTimes) {
        self.vision += o.vision;
        self.world_bias += o.world_bias;
        self.prefill += o.prefill;
        self.draft += o.draft;
        self.score += o.score;
        self.verify += o.verify;
        self.commit += o.commit;
        self.decode += o.decode;
        self.total += o.total;
    }
}

/// Statistics of one query (one action).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct QueryStats {
    /// Target forward passes, prefill included.
    pub target_passes: u32,
    /// Drafter `propose` calls.
    pub drafter_calls: u32,
    /// Drafter forward passes (a tree proposal may take several).
    pub drafter_passes: u32,
    /// Verification rounds (with or without a target pass).
    pub rounds: u32,
    /// Rounds resolved without a target pass.
    pub skipped_rounds: u32,
    /// Draft nodes proposed (roots excluded), summed over rounds.
    pub draft_tokens: u32,
    /// Accepted draft tokens per round.
    pub accepted_per_round: Vec<u32>,
    /// `accepted_per_position[d]`: rounds that accepted a draft token at depth `d + 1`.
    pub accepted_per_position: Vec<u32>,
    /// Tokens filled by a non-target predictor.
    pub filled_tokens: u32,
    /// How each round was resolved.
    pub modes: Vec<RoundMode>,
    /// The similarity each round's proposal carried ([`crate::Proposal::similarity`]: a
    /// retrieval drafter's top-1 score, what verify-skip rules compare); `None` for rounds
    /// without one. One entry per round.
    pub similarity_per_round: Vec<Option<f32>>,
    /// Prompt rows the prefill took from an earlier frame's instead of computing (prefill
    /// reuse; 0 without it).
    pub reused_prefill_rows: u32,
    /// Wall time per stage.
    pub times: StageTimes,
}

impl QueryStats {
    /// Accepted draft tokens over all rounds.
    pub fn accepted_tokens(&self) -> u32 {
        self.accepted_per_round.iter().sum()
    }

    /// `1 + accepted / rounds` (1.0 when there were no rounds).
    pub fn mean_accepted_length(&self) -> f64 {
        if self.rounds == 0 {
            1.0
        } else {
            1.0 + self.accepted_tokens() as f64 / self.rounds as f64
        }
    }

    /// Clears for reuse.
    pub fn clear(&mut self) {
        *self = QueryStats {
            accepted_per_round: std::mem::take(&mut self.accepted_per_round),
            accepted_per_position: std::mem::take(&mut self.accepted_per_position),
            modes: std::mem::take(&mut self.modes),
            similarity_per_round: std::mem::take(&mut self.similarity_per_round),
            ..Default::default()
        };
        self.accepted_per_round.clear();
        self.accepted_per_position.clear();
        self.modes.clear();
        self.similarity_per_round.clear();
    }
}

//! HeiSD's hybrid drafter: retrieval or the draft model per environment step, chosen by the
//! kinematic fused metric of the recent end-effector path (spec `docs/specs/verifiers.md` §3(c)).

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use wasd_spec_loop::{BoxError, DraftContext, Drafter, EpisodeState, Proposal};

use super::RetrievalDrafter;
use crate::kinematics::{FusedMetric, FusedMetricConfig};

/// Which source drafts this environment step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DraftMode {
    /// Retrieval drafting (straight, fast segments).
    Retrieval,
    /// The draft model (curved, slow segments, and before `w` points exist).
    Drafter,
}

/// Hybrid drafter parameters.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct HybridConfig {
    /// Fused metric and boundary.
    pub metric: FusedMetricConfig,
    /// In retrieval mode, retrieve in every round of the action instead of only the first
    /// (default false: the drafter finishes the action \[INFER\]).
    pub retrieve_every_round: bool,
}

/// Picks retrieval or drafter mode per environment step (see the module docs).
#[derive(Debug, Clone)]
pub struct HybridDrafter<D> {
    retrieval: RetrievalDrafter,
    drafter: D,
    config: HybridConfig,
    positions: VecDeque<[f64; 3]>,
    integrated: [f64; 3],
    mode: DraftMode,
    metric: Option<FusedMetric>,
    forced: Option<DraftMode>,
    scratch: Vec<[f64; 3]>,
    explicit_positions: bool,
}

/// The hybrid drafter's episode state (what [`Drafter::take_episode`] moves): the trajectory
/// window, the integrated position, the step's mode, and the wrapped drafter's own state.
struct HybridEpisode {
    positions: VecDeque<[f64; 3]>,
    integrated: [f64; 3],
    explicit_positions: bool,
    mode: DraftMode,
    metric: Option<FusedMetric>,
    inner: Option<EpisodeState>,
}

impl<D: Drafter> HybridDrafter<D> {
    /// A hybrid of `retrieval` and `drafter`.
    pub fn new(retrieval: RetrievalDrafter, drafter: D, config: HybridConfig) -> Self {
        HybridDrafter {
            retrieval,
            drafter,
            config,
            positions: VecDeque::new(),
            integrated: [0.0; 3],
            mode: DraftMode::Drafter,
            metric: None,
            forced: None,
            scratch: Vec::new(),
            explicit_positions: false,
        }
    }

    /// Records the end-effector position after the latest executed action. Once a caller feeds
    /// positions, the integrated-action fallback of [`Drafter::end_action`] stops.
    pub fn observe_position(&mut self, p: [f64; 3]) {
        self.explicit_positions = true;
        self.push_position(p);
    }

    fn push_position(&mut self, p: [f64; 3]) {
        let w = self.config.metric.window.max(2);
        while self.positions.len() >= w {
            self.positions.pop_front();
        }
        self.positions.push_back(p);
    }

    /// Fallback when positions are not available: integrates the first three values of the
    /// decoded action (OpenVLA's Δx, Δy, Δz) into a position and records it.
    pub fn observe_action(&mut self, action: &[f64]) {
        for (p, d) in self.integrated.iter_mut().zip(action.iter().take(3)) {
            if d.is_finite() {
                *p += d;
            }
        }
        self.push_position(self.integrated);
    }

    /// The mode of the current step.
    pub fn mode(&self) -> DraftMode {
        self.mode
    }

    /// The fused metric of the current step, when a full window existed.
    pub fn last_metric(&self) -> Option<FusedMetric> {
        self.metric
    }

    /// The retrieval drafter.
    pub fn retrieval(&self) -> &RetrievalDrafter {
        &self.retrieval
    }

    /// The retrieval drafter, mutably (e.g. [`RetrievalDrafter::set_key`]).
    pub fn retrieval_mut(&mut self) -> &mut RetrievalDrafter {
        &mut self.retrieval
    }

    /// The wrapped drafter.
    pub fn drafter(&self) -> &D {
        &self.drafter
    }

    /// Forces a mode for every following step (`None` = the fused metric decides), for tests
    /// and ablations (pure retrieval SD, pure drafter SD).
    pub fn force_mode(&mut self, mode: Option<DraftMode>) {
        self.forced = mode;
        if let Some(m) = mode {
            self.mode = m;
        }
    }

    fn decide(&mut self) {
        let cfg = &self.config.metric;
        self.metric = None;
        self.mode = DraftMode::Drafter;
        if let Some(m) = self.forced {
            self.mode = m;
            return;
        }
        if self.positions.len() < cfg.window.max(2) {
            return;
        }
        self.scratch.clear();
        self.scratch.extend(self.positions.iter().copied());
        if let Some(m) = cfg.evaluate(&self.scratch) {
            if cfg.selects_retrieval(&m) {
                self.mode = DraftMode::Retrieval;
            }
            self.metric = Some(m);
        }
    }
}

impl<D: Drafter> Drafter for HybridDrafter<D> {
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
        if self.mode == DraftMode::Retrieval && (ctx.round == 0 || self.config.retrieve_every_round)
        {
            self.retrieval.propose(ctx, out)
        } else {
            self.drafter.propose(ctx, out)
        }
    }

    fn proposes_trees(&self) -> bool {
        self.retrieval.proposes_trees() || self.drafter.proposes_trees()
    }

    fn vocab_size(&self) -> Option<usize> {
        self.drafter.vocab_size()
    }

    fn commit(&mut self, accepted: &[u32], tail: &[u32]) {
        self.drafter.commit(accepted, tail);
    }

    /// Without explicit positions, integrates the decoded Δxyz of every executed action (the
    /// documented fallback), so the boundary works inside any policy.
    fn end_action(&mut self, tokens: &[u32], action: &[f64]) {
        self.drafter.end_action(tokens, action);
        if !self.explicit_positions {
            self.observe_action(action);
        }
    }

    fn reset(&mut self) {
        self.drafter.reset();
        self.decide();
    }

    fn reset_episode(&mut self) {
        self.positions.clear();
        self.explicit_positions = false;
        self.integrated = [0.0; 3];
        self.drafter.reset_episode();
        self.decide();
    }

    /// Always: the trajectory window the fused metric reads is per episode.
    fn has_episode_state(&self) -> bool {
        true
    }

    fn take_episode(&mut self) -> Option<EpisodeState> {
        let ep = HybridEpisode {
            positions: std::mem::take(&mut self.positions),
            integrated: self.integrated,
            explicit_positions: self.explicit_positions,
            mode: self.mode,
            metric: self.metric,
            inner: self.drafter.take_episode(),
        };
        self.reset_episode();
        Some(EpisodeState::new(ep))
    }

    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        let ep = state.downcast::<HybridEpisode>("hybrid drafter")?;
        match ep.inner {
            Some(s) => self.drafter.restore_episode(s)?,
            None => self.drafter.reset_episode(),
        }
        self.positions = ep.positions;
        self.integrated = ep.integrated;
        self.explicit_positions = ep.explicit_positions;
        self.mode = ep.mode;
        self.metric = ep.metric;
        Ok(())
    }
}

//! KERV: kinematic-rectified speculative decoding (arXiv 2603.01581; spec `docs/specs/verifiers.md` §2).
//!
//! Every round is Spec-VLA verification with the step's threshold `r_t` (§1, unchanged). Two
//! kinematic mechanisms sit on top:
//!
//! * **Kalman compensation.** On KF-eligible environment steps, the first verification whose
//!   accepted prefix leaves the action short (`g + L < H`: a token error, or a draft too short
//!   to finish the action — the spec's condition, literally) does not lead to more
//!   draft / verify rounds: the remaining positions are filled with the per-DoF Kalman
//!   predictions ([`ScalarKalman`], predict length 1) over the last `AC` executed actions
//!   ([`Tail::Filled`]; the target's correction token is not used). Eligibility is the
//!   [`KfCadence`]: the paper's "after a compensation the next `n = 4` steps use plain SD" or
//!   the released code's `(step + 1) % 4 == 0`. With an empty history the round is plain SD.
//! * **Threshold policy** ([`ThresholdPolicy`]): the paper's kinematic-variability rule
//!   (formula not published; the spec's \[INFER\] rule, see [`KinematicThreshold`]), the released
//!   code's time schedule ([`ScheduleThreshold`]), or a constant.
//!
//! [`KfAlignment::DofAligned`] (default) fills position `p` with the prediction for DoF `p`.
//! [`KfAlignment::ReleasedCode`] reproduces the released code, which builds
//! `committed ⊕ accepted ⊕ kf[g+L−1..H]` (one token too many) and keeps the last `H`: the root
//! is dropped, accepted drafts shift one DoF left, and the action is returned as a
//! [`Tail::Rewrite`].
//!
//! Acceptance is `distance ≤ r_t` with a float `r_t`; bin distances are integers, so this is the
//! released code's `⌊r⌋` limit. The released code's KF branches in the draft tree
//! (`use_kalman_tree`) are not implemented.
//!
//! State (history, last compensation, adaptive threshold) is per episode; the environment step
//! comes from [`VerifyContext::step`].

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use wasd_spec_loop::{BoxError, EpisodeState, Tail, Verdict, Verifier, VerifyContext, VerifyInput};

use crate::kalman::{KalmanConfig, ScalarKalman};
use crate::{longest_accepted_path, verdict_from_path, AcceptedPath, Rho};

/// When the Kalman filter may complete an action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum KfCadence {
    /// Never: KERV is Spec-VLA with KERV's threshold policy.
    Never,
    /// Paper: eligible unless a compensation happened in the last `cooldown` steps (n = 4).
    AfterCooldown {
        /// Steps of plain SD after each compensation (default 4).
        cooldown: usize,
    },
    /// Released code: eligible when `(step + 1) % period == 0` (period 4: steps 3, 7, 11, …),
    /// whatever happened before.
    Periodic {
        /// Period (default 4; 0 means never).
        period: usize,
    },
}

impl Default for KfCadence {
    fn default() -> Self {
        KfCadence::AfterCooldown { cooldown: 4 }
    }
}

/// Which positions the Kalman predictions land on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KfAlignment {
    /// The paper's semantics: position `p` gets DoF `p`'s prediction (default).
    #[default]
    DofAligned,
    /// The released code's off-by-one (spec §2(d)); returns [`Tail::Rewrite`].
    ReleasedCode,
}

/// The paper's kinematic-variability threshold rule. The formula is not published; this is the
/// spec's \[INFER\] rule:
///
/// ```text
/// K_var = Σ_{verified accepted k} |Δbin_k| · scale[dof(k)]      (per action)
/// r ← clamp(r − δ, r_min, r_max)   if K_var > κ_hi
/// r ← clamp(r + δ, r_min, r_max)   if K_var < κ_lo
/// ```
///
/// `scale[d]` is the physical size of one bin of DoF `d`, `(q99 − q01)/255`; empty = `2/255`
/// (normalized units) for every DoF. The κ defaults (0.2 / 0.05 normalized units) are guesses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct KinematicThreshold {
    /// Lower bound (default 5).
    pub r_min: f64,
    /// Upper bound (default 15).
    pub r_max: f64,
    /// Threshold at the start of an episode (default 15).
    pub r_start: f64,
    /// Tighten when `K_var > kappa_hi` (default 0.2).
    pub kappa_hi: f64,
    /// Loosen when `K_var < kappa_lo` (default 0.05).
    pub kappa_lo: f64,
    /// Step `δ` (default 1).
    pub delta: f64,
    /// Bin size per DoF in action units (empty = 2/255 for every DoF).
    pub bin_scale: Vec<f64>,
}

impl Default for KinematicThreshold {
    fn default() -> Self {
        KinematicThreshold {
            r_min: 5.0,
            r_max: 15.0,
            r_start: 15.0,
            kappa_hi: 0.2,
            kappa_lo: 0.05,
            delta: 1.0,
            bin_scale: Vec::new(),
        }
    }
}

/// The released code's time schedule (`tool_utils.py` `compute_dynamic_threshold`):
/// `r(t) = r_min + (r_start − r_min)·exp(−(t/τ)³)`, `τ = T / (ln 10³⁰)^{1/3}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct ScheduleThreshold {
    /// `r(0)` (default 15).
    pub r_start: f64,
    /// The floor (default 3, the released code's; the paper says 5).
    pub r_min: f64,
    /// Planning horizon `T` in steps (default 220, the shipped YAML; the dataclass says 300).
    pub horizon: f64,
}

impl Default for ScheduleThreshold {
    fn default() -> Self {
        ScheduleThreshold {
            r_start: 15.0,
            r_min: 3.0,
            horizon: 220.0,
        }
    }
}

impl ScheduleThreshold {
    /// `r(t)`.
    pub fn at(&self, step: usize) -> f64 {
        let tau = self.horizon / (1e30f64.ln()).cbrt();
        if tau.is_nan() || tau <= 0.0 {
            return self.r_min;
        }
        let x = step as f64 / tau;
        self.r_min + (self.r_start - self.r_min) * (-(x * x * x)).exp()
    }
}

/// How the acceptance threshold `r_t` is chosen per environment step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ThresholdPolicy {
    /// A fixed threshold.
    Constant {
        /// The threshold.
        r: f64,
    },
    /// The paper's adaptive rule (spec \[INFER\] formula), default.
    Kinematic(KinematicThreshold),
    /// The released code's time schedule.
    Schedule(ScheduleThreshold),
}

impl Default for ThresholdPolicy {
    fn default() -> Self {
        ThresholdPolicy::Kinematic(KinematicThreshold::default())
    }
}

/// Every KERV parameter. `Default` = the paper's semantics with the spec's defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct KervConfig {
    /// Action context `AC`: past actions the filter sees (default 10; 0 = the whole episode,
    /// as the released code).
    pub history_window: usize,
    /// Filter noise (Q = 1, R = 1e-3, P0 = 10).
    pub kalman: KalmanConfig,
    /// KF eligibility.
    pub cadence: KfCadence,
    /// DoF alignment of the fill.
    pub alignment: KfAlignment,
    /// Threshold policy.
    pub threshold: ThresholdPolicy,
}

impl Default for KervConfig {
    fn default() -> Self {
        KervConfig {
            history_window: 10,
            kalman: KalmanConfig::default(),
            cadence: KfCadence::default(),
            alignment: KfAlignment::default(),
            threshold: ThresholdPolicy::default(),
        }
    }
}

impl KervConfig {
    /// The paper's semantics with the spec's defaults (= `Default`).
    pub fn paper() -> Self {
        KervConfig::default()
    }

    /// The released code: whole-episode history, periodic cadence, time schedule, misaligned
    /// fill.
    pub fn released_code() -> Self {
        KervConfig {
            history_window: 0,
            kalman: KalmanConfig::default(),
            cadence: KfCadence::Periodic { period: 4 },
            alignment: KfAlignment::ReleasedCode,
            threshold: ThresholdPolicy::Schedule(ScheduleThreshold::default()),
        }
    }
}

/// The KERV verifier (see the module docs).
#[derive(Debug, Clone)]
pub struct Kerv {
    config: KervConfig,
    kalman: ScalarKalman,
    ep: KervEpisode,
    scratch_path: Vec<usize>,
    scratch_prefix: Vec<u32>,
}

/// KERV's episode state (what [`Verifier::take_episode`] moves): executed actions, the
/// adaptive threshold, the KF cadence, and the current action's bookkeeping.
#[derive(Debug, Clone, Default)]
struct KervEpisode {
    history: VecDeque<Vec<u32>>,
    adaptive_r: f64,
    r_t: f64,
    kf_on: bool,
    last_kf_step: Option<usize>,
    kvar: f64,
    compensations: u32,
    compensated_this_step: bool,
}

impl Default for Kerv {
    fn default() -> Self {
        Kerv::new(KervConfig::paper())
    }
}

impl Kerv {
    /// A KERV verifier.
    pub fn new(config: KervConfig) -> Self {
        let kalman = ScalarKalman::new(config.kalman);
        let mut k = Kerv {
            config,
            kalman,
            ep: KervEpisode::default(),
            scratch_path: Vec::new(),
            scratch_prefix: Vec::new(),
        };
        k.reset_episode();
        k
    }

    /// The configuration.
    pub fn config(&self) -> &KervConfig {
        &self.config
    }

    /// The threshold of the current (or last) step.
    pub fn threshold(&self) -> f64 {
        self.ep.r_t
    }

    /// Is the current step KF-eligible?
    pub fn kf_eligible(&self) -> bool {
        self.ep.kf_on
    }

    /// Compensations in this episode.
    pub fn compensations(&self) -> u32 {
        self.ep.compensations
    }

    /// Did the last action end with a Kalman fill?
    pub fn compensated_last_step(&self) -> bool {
        self.ep.compensated_this_step
    }

    /// Executed actions the filter sees, oldest first.
    pub fn history(&self) -> impl Iterator<Item = &[u32]> {
        self.ep.history.iter().map(|a| a.as_slice())
    }

    /// Kinematic variability of the current action so far.
    pub fn kinematic_variability(&self) -> f64 {
        self.ep.kvar
    }

    fn eligible(&self, step: usize) -> bool {
        match self.config.cadence {
            KfCadence::Never => false,
            KfCadence::AfterCooldown { cooldown } => self
                .ep
                .last_kf_step
                .is_none_or(|l| step > l.saturating_add(cooldown)),
            KfCadence::Periodic { period } => period > 0 && (step + 1).is_multiple_of(period),
        }
    }

    fn threshold_for(&self, step: usize) -> f64 {
        let r = match &self.config.threshold {
            ThresholdPolicy::Constant { r } => *r,
            ThresholdPolicy::Kinematic(_) => self.ep.adaptive_r,
            ThresholdPolicy::Schedule(s) => s.at(step),
        };
        if r.is_nan() {
            0.0
        } else {
            r.max(0.0)
        }
    }

    /// The Kalman prediction for action position `position` over the history window, using
    /// only the action tokens of the codec; `None` without history.
    pub fn predict_position(
        &self,
        position: usize,
        codec: &dyn wasd_spec_loop::ActionCodec,
    ) -> Option<u32> {
        let h: Vec<u32> = self
            .ep
            .history
            .iter()
            .filter_map(|a| a.get(position).copied())
            .filter(|&t| codec.is_action_token(t))
            .collect();
        let t = self.kalman.predict_token(&h)?;
        // The prediction lies between action tokens; a codec with holes falls back to the last.
        Some(if codec.is_action_token(t) {
            t
        } else {
            *h.last()?
        })
    }

    fn predictions(
        &self,
        from: usize,
        horizon: usize,
        codec: &dyn wasd_spec_loop::ActionCodec,
    ) -> Option<Vec<u32>> {
        // Tokens that do not map to DoFs have no per-DoF filter.
        codec.dof_of_position(0)?;
        (from..horizon)
            .map(|p| self.predict_position(p, codec))
            .collect()
    }

    fn accumulate_kvar(&mut self, input: &VerifyInput<'_>, best: AcceptedPath, accepted: usize) {
        let ThresholdPolicy::Kinematic(k) = &self.config.threshold else {
            return;
        };
        let Some(refs) = input.target_next else {
            return;
        };
        let tree = input.tree();
        let codec = input.ctx.codec;
        let node = tree.ancestor_at_depth(best.leaf, accepted);
        tree.path_to(node, &mut self.scratch_path);
        self.scratch_prefix.clear();
        self.scratch_prefix.extend_from_slice(input.ctx.committed);
        for w in self.scratch_path.windows(2) {
            let (parent, n) = (w[0], w[1]);
            let pos = self.scratch_prefix.len();
            let tok = tree.token(n);
            let d = codec
                .distance(&self.scratch_prefix, tok, refs[parent])
                .unwrap_or(0.0);
            let scale = k.bin_scale.get(pos).copied().unwrap_or(2.0 / 255.0);
            self.ep.kvar += d * scale;
            self.scratch_prefix.push(tok);
        }
    }
}

impl Verifier for Kerv {
    fn name(&self) -> &str {
        "kerv"
    }

    fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict {
        let codec = input.ctx.codec;
        let rho = self.ep.r_t;
        let best = longest_accepted_path(input, |prefix, draft, target| {
            Rho::accepts(codec, rho, prefix, draft, target)
        });
        let ctx = &input.ctx;
        let accepted = best.accepted.min(ctx.remaining());
        self.accumulate_kvar(input, best, accepted);
        let decided = ctx.decided() + accepted;
        if self.ep.kf_on && decided < ctx.horizon {
            let tree = input.tree();
            let fill = match self.config.alignment {
                KfAlignment::DofAligned => self
                    .predictions(decided, ctx.horizon, codec)
                    .map(Tail::Filled),
                KfAlignment::ReleasedCode => {
                    // committed ⊕ accepted ⊕ kf[g+L−1..H], keep the last H.
                    self.predictions(decided.saturating_sub(1), ctx.horizon, codec)
                        .map(|kf| {
                            let node = tree.ancestor_at_depth(best.leaf, accepted);
                            tree.path_to(node, &mut self.scratch_path);
                            let mut seq: Vec<u32> = ctx.committed.to_vec();
                            seq.extend(self.scratch_path[1..].iter().map(|&n| tree.token(n)));
                            seq.extend(kf);
                            let skip = seq.len().saturating_sub(ctx.horizon);
                            Tail::Rewrite(seq.split_off(skip))
                        })
                }
            };
            if let Some(tail) = fill {
                self.ep.last_kf_step = Some(ctx.step);
                self.ep.compensations += 1;
                self.ep.compensated_this_step = true;
                self.ep.kf_on = false;
                return Verdict {
                    path: best.path,
                    accepted,
                    tail,
                };
            }
        }
        verdict_from_path(input, best)
    }

    fn begin_action(&mut self, ctx: &VerifyContext<'_>) {
        self.ep.kf_on = self.eligible(ctx.step);
        self.ep.r_t = self.threshold_for(ctx.step);
        self.ep.kvar = 0.0;
        self.ep.compensated_this_step = false;
    }

    fn end_action(&mut self, tokens: &[u32], _ctx: &VerifyContext<'_>) {
        let w = self.config.history_window;
        while w > 0 && self.ep.history.len() >= w {
            self.ep.history.pop_front();
        }
        self.ep.history.push_back(tokens.to_vec());
        if let ThresholdPolicy::Kinematic(k) = &self.config.threshold {
            let (lo, hi) = (k.r_min.min(k.r_max), k.r_max.max(k.r_min));
            let mut r = self.ep.adaptive_r;
            if self.ep.kvar > k.kappa_hi {
                r -= k.delta;
            } else if self.ep.kvar < k.kappa_lo {
                r += k.delta;
            }
            self.ep.adaptive_r = if r.is_nan() { lo } else { r.clamp(lo, hi) };
        }
        self.ep.kf_on = false;
    }

    fn reset_episode(&mut self) {
        self.ep = KervEpisode::default();
        self.ep.adaptive_r = match &self.config.threshold {
            ThresholdPolicy::Kinematic(k) => {
                let (lo, hi) = (k.r_min.min(k.r_max), k.r_max.max(k.r_min));
                if k.r_start.is_nan() {
                    hi
                } else {
                    k.r_start.clamp(lo, hi)
                }
            }
            _ => 0.0,
        };
        self.ep.r_t = self.threshold_for(0);
    }

    /// Always: the history, the adaptive threshold and the KF cadence are per episode.
    fn has_episode_state(&self) -> bool {
        true
    }

    fn take_episode(&mut self) -> Option<EpisodeState> {
        let ep = std::mem::take(&mut self.ep);
        self.reset_episode();
        Some(EpisodeState::new(ep))
    }

    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        self.ep = state.downcast::<KervEpisode>("kerv")?;
        Ok(())
    }
}

//! The adaptive draft shape (`shape = "auto"`): the chain length per round that minimizes the
//! expected time per action, from costs and acceptance measured while the policy runs.
//!
//! Cost model. An action has `H` tokens; the prefill decides the first, so a round starts with
//! `g` tokens decided (`1 ≤ g < H`). A round with a `γ`-token chain costs `c(first, γ)` (draft,
//! score of `γ + 1` nodes, verify and commit; `first` = the round right after the prefill, whose
//! draft also syncs the drafter with the prompt) and accepts `k ≤ γ` tokens, the draft token at
//! action position `p` with probability `a[p]` given that its parent was accepted. It then adds a
//! correction (or the bonus token), so the next round starts at `min(g + k + 1, H)`. `γ = 0` is a
//! plain autoregressive step (cost `c(·, 0)`): the drafter then misses the step's rows, so once a
//! round is autoregressive the rest of the action is too. Dynamic programming over `g`
//! ([`plan`]) gives the expected decoding time and the best `γ` for every `g`; `γ = 0` wins ties,
//! and the all-autoregressive schedule is always a candidate, so by the model the plan is never
//! slower than plain AR.
//!
//! Measurement ([`AutoShape`]): a round's cost is the sum of its stages, each the lower quartile
//! of its last [`WINDOW`] samples (preemption on a shared machine only ever adds time, so a low
//! quantile is the robust estimate): the draft by `(first, γ)`, the target pass by `γ` (a chain
//! of `γ` scores `γ + 1` nodes, first round or not), verify + commit by `γ`. Acceptance is
//! counted per action position and chain depth, shrunk towards the position's estimate where a
//! cell has few samples. The first `calibration` actions cycle `γ` through `0, 1, …, γ_max` (a
//! fixed schedule), so every candidate is measured before it is chosen.
//!
//! Determinism. With a lossless verifier the shape never changes the tokens, so the plan is
//! recomputed before every action from everything measured so far, and every
//! [`EXPLORE_EVERY`]-th action runs the next length of the calibration cycle to keep the
//! estimates of unused lengths current. With a relaxed verifier the
//! shape changes the tokens, so the plan is computed once, when calibration ends, and frozen:
//! every later action uses it. The calibration schedule is fixed, but the frozen plan rests on
//! measured times, so two processes (or machines) may freeze different plans; pin the shape with
//! `shape = "chain"` where outputs must not depend on the machine.

/// Stage-time samples kept per key.
pub const WINDOW: usize = 32;

/// With a lossless verifier, every `EXPLORE_EVERY`-th action after calibration runs the next
/// chain length of the calibration cycle instead of the plan, so that the costs of lengths the
/// plan does not use stay current (the machine's load changes; outputs do not).
pub const EXPLORE_EVERY: usize = 16;

/// Samples a cost needs before its chain length is a candidate.
pub const MIN_SAMPLES: usize = 3;

/// Prior weight (in samples) pulling a `(position, depth)` acceptance cell towards its position.
const SHRINK: f64 = 4.0;

/// Settings of the adaptive shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AutoShapeConfig {
    /// Longest chain considered (`γ_max ≥ 1`).
    pub max_gamma: usize,
    /// Actions decoded on the fixed calibration schedule before the plan is chosen.
    pub calibration: usize,
    /// Whether the verifier is lossless (re-plan every action) or relaxed (freeze the plan).
    pub lossless: bool,
}

/// The best chain length for every number of decided tokens, and the expected cost.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// `gamma[g]` for `g` decided tokens (`gamma[0]` unused); 0 = autoregressive from there on.
    pub gamma: Vec<usize>,
    /// Expected time of the rounds of one action under this plan (cost units of the input).
    pub expected: f64,
    /// Expected time of the rounds of one action decoded autoregressively.
    pub autoregressive: f64,
}

/// Round costs by `(first round, γ)`; `None` = not measured (that `γ` is not a candidate).
pub trait RoundCosts {
    /// Expected cost of a round with a `gamma`-token chain (`gamma = 0`: an AR step).
    fn cost(&self, first: bool, gamma: usize) -> Option<f64>;
}

impl<F: Fn(bool, usize) -> Option<f64>> RoundCosts for F {
    fn cost(&self, first: bool, gamma: usize) -> Option<f64> {
        self(first, gamma)
    }
}

/// Acceptance probabilities: `accept(p, d)` for a draft token at action position `p` and chain
/// depth `d ≥ 1`, given its parent was accepted.
pub trait Acceptance {
    /// The probability (clamped to `[0, 1]` by the planner).
    fn accept(&self, position: usize, depth: usize) -> f64;
}

impl Acceptance for [f64] {
    /// By position only.
    fn accept(&self, position: usize, _depth: usize) -> f64 {
        self.get(position).copied().unwrap_or(0.0)
    }
}

impl Acceptance for Vec<f64> {
    fn accept(&self, position: usize, depth: usize) -> f64 {
        self.as_slice().accept(position, depth)
    }
}

/// Dynamic programming over the decided count: the plan that minimizes the expected time of an
/// action's rounds, given round costs and acceptance probabilities. Without a measured AR step
/// cost the AR schedule's cost is taken as infinite.
pub fn plan(
    horizon: usize,
    max_gamma: usize,
    costs: &impl RoundCosts,
    accept: &(impl Acceptance + ?Sized),
) -> Plan {
    let h = horizon.max(1);
    let ar_step = |first: bool| costs.cost(first, 0).unwrap_or(f64::INFINITY);
    // ar[g]: the rest of the action decoded autoregressively from g decided tokens.
    let mut ar = vec![0.0; h + 1];
    for g in (1..h).rev() {
        ar[g] = ar_step(g == 1) + ar[g + 1];
    }
    let mut best = vec![0.0; h + 1];
    let mut gamma = vec![0; h + 1];
    for g in (1..h).rev() {
        best[g] = ar[g];
        let remaining = h - g;
        for gm in 1..=max_gamma.min(remaining) {
            let Some(c) = costs.cost(g == 1, gm).filter(|c| c.is_finite()) else {
                continue;
            };
            // P(exactly k accepted) for k < gm, then all gm accepted.
            let mut reach = 1.0;
            let mut expect = c;
            for k in 0..gm {
                let p = accept.accept(g + k, k + 1).clamp(0.0, 1.0);
                expect += reach * (1.0 - p) * best[(g + k + 1).min(h)];
                reach *= p;
            }
            expect += reach * best[(g + gm + 1).min(h)];
            if expect < best[g] {
                best[g] = expect;
                gamma[g] = gm;
            }
        }
    }
    Plan {
        gamma,
        expected: best[1.min(h)],
        autoregressive: ar[1.min(h)],
    }
}

#[derive(Debug, Clone, Default)]
struct Samples {
    v: Vec<f64>,
    next: usize,
}

impl Samples {
    fn push(&mut self, x: f64) {
        if !x.is_finite() {
            return;
        }
        if self.v.len() < WINDOW {
            self.v.push(x);
        } else {
            self.v[self.next] = x;
        }
        self.next = (self.next + 1) % WINDOW;
    }

    /// The lower quartile, once there are [`MIN_SAMPLES`].
    fn low(&self) -> Option<f64> {
        if self.v.len() < MIN_SAMPLES {
            return None;
        }
        let mut s = self.v.clone();
        s.sort_by(f64::total_cmp);
        Some(s[s.len() / 4])
    }
}

/// One finished round, as the policy reports it (times in seconds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoundSample {
    /// Tokens decided when the round started.
    pub decided: usize,
    /// The first round after the prefill?
    pub first: bool,
    /// Draft tokens proposed (0 = an autoregressive step).
    pub drafted: usize,
    /// Draft tokens accepted.
    pub accepted: usize,
    /// Drafting time.
    pub draft: f64,
    /// Target pass time.
    pub score: f64,
    /// Verify + commit time.
    pub rest: f64,
}

/// The measured state of the adaptive shape; the policy asks it for each round's chain length
/// and reports each round back.
#[derive(Debug, Clone)]
pub struct AutoShape {
    config: AutoShapeConfig,
    horizon: usize,
    /// Draft time by γ: [later, first].
    draft: Vec<[Samples; 2]>,
    /// Target pass time by γ.
    score: Vec<Samples>,
    /// Verify + commit time by γ.
    rest: Vec<Samples>,
    /// Acceptance counts by position and depth (`[p][d]`, `d ≥ 1`).
    reached: Vec<Vec<u64>>,
    accepted: Vec<Vec<u64>>,
    actions: usize,
    current: Vec<usize>,
    frozen: Option<Plan>,
}

/// Measured acceptance: per `(position, depth)` cell, shrunk towards the position's estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredAcceptance {
    /// By position (uniform prior).
    pub by_position: Vec<f64>,
    /// By position and depth.
    pub cells: Vec<Vec<f64>>,
}

impl Acceptance for MeasuredAcceptance {
    fn accept(&self, position: usize, depth: usize) -> f64 {
        self.cells
            .get(position)
            .and_then(|c| c.get(depth))
            .copied()
            .unwrap_or(0.0)
    }
}

impl AutoShape {
    /// A fresh state for actions of `horizon` tokens.
    pub fn new(config: AutoShapeConfig, horizon: usize) -> AutoShape {
        let config = AutoShapeConfig {
            max_gamma: config.max_gamma.max(1),
            ..config
        };
        let n = config.max_gamma + 1;
        AutoShape {
            config,
            horizon,
            draft: vec![Default::default(); n],
            score: vec![Default::default(); n],
            rest: vec![Default::default(); n],
            reached: vec![vec![0; n]; horizon + 1],
            accepted: vec![vec![0; n]; horizon + 1],
            actions: 0,
            current: vec![0; horizon + 1],
            frozen: None,
        }
    }

    /// The settings.
    pub fn config(&self) -> AutoShapeConfig {
        self.config
    }

    /// Whether the calibration actions are over.
    pub fn calibrated(&self) -> bool {
        self.actions >= self.config.calibration
    }

    /// The acceptance estimates.
    pub fn acceptance(&self) -> MeasuredAcceptance {
        let by_position: Vec<f64> = self
            .reached
            .iter()
            .zip(&self.accepted)
            .map(|(r, a)| {
                let (r, a) = (r.iter().sum::<u64>(), a.iter().sum::<u64>());
                (a as f64 + 1.0) / (r as f64 + 2.0)
            })
            .collect();
        let cells = self
            .reached
            .iter()
            .zip(&self.accepted)
            .zip(&by_position)
            .map(|((r, a), &prior)| {
                r.iter()
                    .zip(a)
                    .map(|(&r, &a)| (a as f64 + SHRINK * prior) / (r as f64 + SHRINK))
                    .collect()
            })
            .collect();
        MeasuredAcceptance { by_position, cells }
    }

    /// The estimated stage costs of a `(first, γ)` round: draft, target pass, verify + commit
    /// (seconds, `None` until measured).
    pub fn stage_costs(
        &self,
        first: bool,
        gamma: usize,
    ) -> (Option<f64>, Option<f64>, Option<f64>) {
        let draft = if gamma == 0 {
            Some(0.0)
        } else {
            self.draft
                .get(gamma)
                .and_then(|d| d[usize::from(first)].low())
        };
        (
            draft,
            self.score.get(gamma).and_then(Samples::low),
            self.rest.get(gamma).and_then(Samples::low),
        )
    }

    /// The estimated cost of a `(first, γ)` round, seconds (`None` until measured).
    pub fn cost(&self, first: bool, gamma: usize) -> Option<f64> {
        let draft = if gamma == 0 {
            0.0
        } else {
            self.draft.get(gamma)?[usize::from(first)].low()?
        };
        Some(draft + self.score.get(gamma)?.low()? + self.rest.get(gamma)?.low()?)
    }

    /// The plan from everything measured so far.
    pub fn current_plan(&self) -> Plan {
        plan(
            self.horizon,
            self.config.max_gamma,
            &|first, g| self.cost(first, g),
            &self.acceptance(),
        )
    }

    /// The frozen plan of a relaxed verifier, once calibration is over.
    pub fn frozen_plan(&self) -> Option<&Plan> {
        self.frozen.as_ref()
    }

    /// Called at the start of every action: fixes the chain lengths of its rounds.
    pub fn begin_action(&mut self) {
        let h = self.horizon;
        if !self.calibrated() {
            let g = self.actions % (self.config.max_gamma + 1);
            self.current = vec![g; h + 1];
        } else if self.config.lossless {
            let since = self.actions - self.config.calibration;
            self.current = if since % EXPLORE_EVERY == EXPLORE_EVERY - 1 {
                let g = (since / EXPLORE_EVERY) % (self.config.max_gamma + 1);
                vec![g; h + 1]
            } else {
                self.current_plan().gamma
            };
        } else {
            if self.frozen.is_none() {
                self.frozen = Some(self.current_plan());
            }
            let frozen = self.frozen.as_ref().expect("just set");
            self.current = frozen.gamma.clone();
        }
        self.actions += 1;
    }

    /// The chain length for a round starting with `decided` tokens (0 = autoregressive).
    pub fn gamma(&self, decided: usize) -> usize {
        self.current.get(decided).copied().unwrap_or(0)
    }

    /// Reports a finished round.
    pub fn observe(&mut self, r: RoundSample) {
        let g = r.drafted;
        if g >= self.score.len() {
            return;
        }
        if g > 0 {
            self.draft[g][usize::from(r.first)].push(r.draft);
        }
        self.score[g].push(r.score);
        self.rest[g].push(r.rest);
        for d in 1..=g.min(r.accepted + 1) {
            let p = r.decided + d - 1;
            if p < self.reached.len() {
                self.reached[p][d] += 1;
                if d <= r.accepted {
                    self.accepted[p][d] += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;

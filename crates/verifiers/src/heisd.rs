//! HeiSD: hybrid retrieval / drafter speculative decoding with verify-skip and sequence-wise
//! relaxed acceptance (arXiv 2603.17573; spec `docs/specs/verifiers.md` §3). HeiSD has no public code;
//! the pieces marked \[INFER\] are reconstructions and are configurable.
//!
//! * [`RetrievalDrafter`] queries a [`RetrievalStore`](crate::RetrievalStore) for the top-K demonstration actions and
//!   builds the **sequence-level tree** over the positions still missing: level S1 (xyz), S2
//!   (rotation), S3 (gripper). Groups may be cross-combined across candidates, except that an
//!   exact group (the gripper) is only taken from the candidate of the group before it. Path 0
//!   is always the top-1 candidate. It attaches the verify-skip similarity
//!   ([`Proposal::similarity`]) and marks its proposals [`ProposalSource::Retrieval`].
//! * [`HeiSd`] verifies retrieval proposals **sequence-wise** — a group is accepted as a whole
//!   when every token is within `per_token` bins of the target's token, the group's aggregate
//!   deviation is within `per_group` and exact groups match exactly — and skips the target pass
//!   when the similarity reaches the verify-skip threshold `T_skip` (committing path 0, the
//!   top-1 candidate, in full). `T_skip` moves by `Δ` on per-episode feedback
//!   ([`HeiSd::episode_feedback`]). Drafter proposals get token-level Spec-VLA verification
//!   with `drafter_rho` (default 0, strict).
//! * [`HybridDrafter`] wraps a retrieval drafter and any other drafter and picks the mode per
//!   environment step from the kinematic fused metric ([`crate::kinematics`]) of the last `w`
//!   end-effector positions, fed with [`HybridDrafter::observe_position`] (or integrated
//!   deltas, [`HybridDrafter::observe_action`], a documented fallback). Before `w` points exist
//!   it uses the drafter. In retrieval mode, retrieval drafts the first round of the action and
//!   the drafter finishes it \[INFER\].
//!
//! Decided tokens of a partly decided group (the root in round 0) are the target's and count
//! as deviation 0 \[INFER\]; so in round 0 an accepted prefix ends at positions 3, 6 or 7.

use serde::{Deserialize, Serialize};
use wasd_spec_loop::{
    ActionCodec, Proposal, ProposalSource, Tail, Verdict, Verifier, VerifyContext, VerifyInput,
};

// The drafters HeiSD was designed with live in `crate::drafters`; re-exported here so the
// method reads as one module and older paths keep working.
pub use crate::drafters::{
    DraftMode, HybridConfig, HybridDrafter, KeySource, RetrievalConfig, RetrievalDrafter,
    RetrievalScope, SkipFeature,
};
use crate::{longest_accepted_path, verdict_from_path, AcceptedPath, Rho};

/// A kinematic group of action positions `start..end`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenGroup {
    /// First position.
    pub start: usize,
    /// One past the last position.
    pub end: usize,
    /// Zero tolerance (the gripper).
    pub exact: bool,
}

/// HeiSD's groups for 7-DoF actions: S1 = xyz (0..3), S2 = rotation (3..6), S3 = gripper (6,
/// exact).
pub fn default_groups() -> Vec<TokenGroup> {
    vec![
        TokenGroup {
            start: 0,
            end: 3,
            exact: false,
        },
        TokenGroup {
            start: 3,
            end: 6,
            exact: false,
        },
        TokenGroup {
            start: 6,
            end: 7,
            exact: true,
        },
    ]
}

/// The group containing `position`; positions outside every group form singleton non-exact
/// groups.
pub fn group_of(groups: &[TokenGroup], position: usize) -> TokenGroup {
    groups
        .iter()
        .copied()
        .find(|g| g.start <= position && position < g.end)
        .unwrap_or(TokenGroup {
            start: position,
            end: position + 1,
            exact: false,
        })
}

/// How a group's token deviations are aggregated for the `per_group` bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Aggregator {
    /// Σ b_j (default; the spec's reading).
    #[default]
    Sum,
    /// mean b_j.
    Mean,
    /// √Σ b_j².
    L2,
}

impl Aggregator {
    /// Aggregate of the deviations.
    pub fn apply(&self, devs: &[f64]) -> f64 {
        match self {
            Aggregator::Sum => devs.iter().sum(),
            Aggregator::Mean if devs.is_empty() => 0.0,
            Aggregator::Mean => devs.iter().sum::<f64>() / devs.len() as f64,
            Aggregator::L2 => devs.iter().map(|d| d * d).sum::<f64>().sqrt(),
        }
    }
}

/// Verify-skip parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct VerifySkipConfig {
    /// Skip at all (default true).
    pub enabled: bool,
    /// Initial `T_skip`, calibrated offline on historical pairs (`python -m
    /// wasd_eval.calibrate_skip`: the spec's minimum similarity of acceptable pairs, or the
    /// lowest threshold with a given precision). Default 1.01: never skip until calibrated (a
    /// skipped action is committed unverified, so an uncalibrated threshold replays the store
    /// open loop).
    pub threshold: f32,
    /// Feedback step `Δ` (default 0.01): success lowers `T_skip`, failure raises it \[INFER\].
    pub delta: f32,
    /// `T_skip` is kept in `[min_threshold, max_threshold]` (default 0 … 1.01; above 1 never
    /// skips).
    pub min_threshold: f32,
    /// See `min_threshold`.
    pub max_threshold: f32,
}

impl Default for VerifySkipConfig {
    fn default() -> Self {
        VerifySkipConfig {
            enabled: true,
            threshold: 1.01,
            delta: 0.01,
            min_threshold: 0.0,
            max_threshold: 1.01,
        }
    }
}

/// Every HeiSD verifier parameter. `Default` = the spec's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct HeiSdConfig {
    /// Kinematic groups (default xyz / rotation / gripper).
    pub groups: Vec<TokenGroup>,
    /// Per-token bound `bias_{a_j}` in the codec's unit (default 15).
    pub per_token: f64,
    /// Per-group bound `bias_seq` on the aggregate (default 30).
    pub per_group: f64,
    /// Group aggregate (default sum).
    pub aggregator: Aggregator,
    /// Verify-skip.
    pub skip: VerifySkipConfig,
    /// Spec-VLA tolerance for drafter-mode proposals (default 0 = strict).
    pub drafter_rho: f64,
}

impl Default for HeiSdConfig {
    fn default() -> Self {
        HeiSdConfig {
            groups: default_groups(),
            per_token: 15.0,
            per_group: 30.0,
            aggregator: Aggregator::Sum,
            skip: VerifySkipConfig::default(),
            drafter_rho: 0.0,
        }
    }
}

/// The HeiSD verifier (see the module docs).
#[derive(Debug, Clone)]
pub struct HeiSd {
    config: HeiSdConfig,
    skip_threshold: f32,
    skipped: u32,
    path: Vec<usize>,
    prefix: Vec<u32>,
    devs: Vec<f64>,
}

impl Default for HeiSd {
    fn default() -> Self {
        HeiSd::new(HeiSdConfig::default())
    }
}

impl HeiSd {
    /// A HeiSD verifier.
    pub fn new(config: HeiSdConfig) -> Self {
        HeiSd {
            skip_threshold: config.skip.threshold,
            config,
            skipped: 0,
            path: Vec::new(),
            prefix: Vec::new(),
            devs: Vec::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &HeiSdConfig {
        &self.config
    }

    /// The current verify-skip threshold `T_skip`.
    pub fn skip_threshold(&self) -> f32 {
        self.skip_threshold
    }

    /// Rounds skipped since construction.
    pub fn skipped_rounds(&self) -> u32 {
        self.skipped
    }

    /// Per-episode task feedback: success lowers `T_skip` by `Δ` (more skipping), failure
    /// raises it \[INFER\].
    pub fn episode_feedback(&mut self, success: bool) {
        let s = &self.config.skip;
        let t = if success {
            self.skip_threshold - s.delta
        } else {
            self.skip_threshold + s.delta
        };
        let (lo, hi) = (
            s.min_threshold.min(s.max_threshold),
            s.max_threshold.max(s.min_threshold),
        );
        self.skip_threshold = if t.is_nan() { hi } else { t.clamp(lo, hi) };
    }

    /// Does the group passing test hold for these deviations?
    pub fn group_ok(&self, group: &TokenGroup, devs: &[f64]) -> bool {
        if group.exact {
            return devs.iter().all(|&d| d == 0.0);
        }
        devs.iter().all(|&d| d <= self.config.per_token)
            && self.config.aggregator.apply(devs) <= self.config.per_group
    }

    /// Sequence-wise acceptance of a retrieval tree: the longest prefix made of whole accepted
    /// groups, first path in leaf (= DFS, for equal-depth leaves) order on ties.
    pub fn sequence_accept(&mut self, input: &VerifyInput<'_>) -> AcceptedPath {
        let tree = input.tree();
        let refs = input
            .target_next
            .expect("sequence acceptance needs the target pass");
        let codec: &dyn ActionCodec = input.ctx.codec;
        let g = input.ctx.decided();
        let mut best = AcceptedPath {
            path: 0,
            leaf: 0,
            accepted: 0,
        };
        let mut first = true;
        let leaves: Vec<usize> = tree.leaves().collect();
        for (i, &leaf) in leaves.iter().enumerate() {
            tree.path_to(leaf, &mut self.path);
            self.prefix.clear();
            self.prefix.extend_from_slice(input.ctx.committed);
            self.devs.clear();
            let mut accepted = 0;
            for d in 1..self.path.len() {
                let (parent, node) = (self.path[d - 1], self.path[d]);
                let pos = g + d - 1;
                let tok = tree.token(node);
                let dev = match codec.distance(&self.prefix, tok, refs[parent]) {
                    Some(x) => x,
                    None if tok == refs[parent] => 0.0,
                    None => f64::INFINITY,
                };
                self.devs.push(dev);
                self.prefix.push(tok);
                let group = group_of(&self.config.groups, pos);
                let group_end = group.end.min(input.ctx.horizon);
                if pos + 1 == group_end || pos + 1 == input.ctx.horizon {
                    let ok = self.group_ok(&group, &self.devs);
                    self.devs.clear();
                    if !ok {
                        break;
                    }
                    accepted = d;
                }
            }
            if first || accepted > best.accepted {
                best = AcceptedPath {
                    path: i,
                    leaf,
                    accepted,
                };
                first = false;
            }
        }
        best
    }
}

impl Verifier for HeiSd {
    fn name(&self) -> &str {
        "heisd"
    }

    fn wants_target_pass(&mut self, proposal: &Proposal, ctx: &VerifyContext<'_>) -> bool {
        let s = &self.config.skip;
        let skip = s.enabled
            && proposal.source == ProposalSource::Retrieval
            && proposal
                .similarity
                .is_some_and(|x| x >= self.skip_threshold)
            && proposal
                .tree
                .leaves()
                .next()
                .is_some_and(|l| proposal.tree.depth(l) >= ctx.remaining());
        !skip
    }

    fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict {
        let tree = input.tree();
        if input.target_next.is_none() {
            // Verify-skip: the top-1 candidate (path 0) in full.
            self.skipped += 1;
            let leaf = tree.leaves().next().unwrap_or(0);
            return Verdict {
                path: 0,
                accepted: tree.depth(leaf).min(input.ctx.remaining()),
                tail: Tail::Complete,
            };
        }
        let best = if input.proposal.source == ProposalSource::Retrieval {
            self.sequence_accept(input)
        } else {
            let codec = input.ctx.codec;
            let rho = self.config.drafter_rho;
            longest_accepted_path(input, |prefix, draft, target| {
                Rho::accepts(codec, rho, prefix, draft, target)
            })
        };
        verdict_from_path(input, best)
    }
}

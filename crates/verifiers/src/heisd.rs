//! HeiSD: hybrid retrieval / drafter speculative decoding with verify-skip and sequence-wise
//! relaxed acceptance (arXiv 2603.17573; spec `docs/specs/verifiers.md` §3). HeiSD has no public code;
//! the pieces marked \[INFER\] are reconstructions and are configurable.
//!
//! * [`RetrievalDrafter`] queries a [`RetrievalStore`] for the top-K demonstration actions and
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

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use wasd_spec_loop::{
    ActionCodec, BoxError, DraftContext, DraftTree, Drafter, EpisodeState, Proposal,
    ProposalSource, Tail, Verdict, Verifier, VerifyContext, VerifyInput,
};

use crate::kinematics::{FusedMetric, FusedMetricConfig};
use crate::retrieval::{cosine, Hit, RetrievalStore};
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

/// Where the retrieval query vector comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KeySource {
    /// Mean over patches of the (world-biased) patch embeddings; width = key dimension
    /// (default).
    #[default]
    MeanPatch,
    /// All patch embeddings flattened; length = key dimension.
    Flatten,
    /// The vector set with [`RetrievalDrafter::set_key`] before the query.
    Explicit,
}

/// What the verify-skip similarity compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipFeature {
    /// Cosine of the target's lm_head input (last hidden row after prefill) and the top-1
    /// entry's stored feature (default; no similarity when either is missing).
    #[default]
    LmHead,
    /// The retrieval key similarity of the top-1 entry (for stores without features).
    Key,
    /// No similarity (never skip).
    None,
}

/// Which entries of the store a query searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RetrievalScope {
    /// Every entry (default; works with any store).
    #[default]
    All,
    /// Only the collection named like the query's instruction (HeiSD: one collection per task,
    /// the task known at run time). Needs a store with collections; an instruction that names
    /// none of them is an error.
    Task,
}

/// Retrieval drafter parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct RetrievalConfig {
    /// Candidates `K` (default 4; the paper says only K > 1).
    pub top_k: usize,
    /// Query vector.
    pub key: KeySource,
    /// Verify-skip similarity.
    pub skip_feature: SkipFeature,
    /// Cross-combine non-exact groups across candidates (default true).
    pub cross_combine: bool,
    /// Cap on root-to-leaf paths (default 64).
    pub max_paths: usize,
    /// Kinematic groups (must match the verifier's; default xyz / rotation / gripper).
    pub groups: Vec<TokenGroup>,
    /// Which entries a query searches (default all).
    pub scope: RetrievalScope,
}

impl Default for RetrievalConfig {
    fn default() -> Self {
        RetrievalConfig {
            scope: RetrievalScope::All,
            top_k: 4,
            key: KeySource::MeanPatch,
            skip_feature: SkipFeature::LmHead,
            cross_combine: true,
            max_paths: 64,
            groups: default_groups(),
        }
    }
}

/// Drafts from a [`RetrievalStore`] (see the module docs).
#[derive(Debug, Clone)]
pub struct RetrievalDrafter {
    store: RetrievalStore,
    config: RetrievalConfig,
    key: Vec<f32>,
    hits: Vec<Hit>,
    paths: Vec<Vec<u32>>,
    /// The last instruction a task-scoped query resolved, and its collection.
    task: Option<(String, usize)>,
}

impl RetrievalDrafter {
    /// A drafter over `store`.
    pub fn new(store: RetrievalStore, config: RetrievalConfig) -> Self {
        RetrievalDrafter {
            store,
            config,
            key: Vec::new(),
            hits: Vec::new(),
            paths: Vec::new(),
            task: None,
        }
    }

    /// The store.
    pub fn store(&self) -> &RetrievalStore {
        &self.store
    }

    /// The configuration.
    pub fn config(&self) -> &RetrievalConfig {
        &self.config
    }

    /// Sets the query vector for [`KeySource::Explicit`].
    pub fn set_key(&mut self, key: &[f32]) {
        self.key.clear();
        self.key.extend_from_slice(key);
    }

    /// The hits of the latest proposal, best first (their look-ahead tokens are in the store).
    pub fn last_hits(&self) -> &[Hit] {
        &self.hits
    }

    fn query(&mut self, ctx: &DraftContext<'_>) -> Result<(), BoxError> {
        let dim = self.store.key_dim();
        match self.config.key {
            KeySource::Explicit => {}
            KeySource::MeanPatch => {
                let p = ctx.patches;
                if p.width != dim {
                    return Err(format!(
                        "patch width {} differs from the retrieval key dimension {dim}",
                        p.width
                    )
                    .into());
                }
                self.key.clear();
                self.key.resize(dim, 0.0);
                let rows = p.data.len() / dim.max(1);
                for row in p.data.chunks_exact(dim) {
                    for (k, x) in self.key.iter_mut().zip(row) {
                        *k += x / rows as f32;
                    }
                }
            }
            KeySource::Flatten => {
                self.key.clear();
                self.key.extend_from_slice(&ctx.patches.data);
            }
        }
        let collection = match self.config.scope {
            RetrievalScope::All => None,
            RetrievalScope::Task => Some(self.task_collection(ctx.observation.instruction)?),
        };
        let mut hits = std::mem::take(&mut self.hits);
        let r = self
            .store
            .top_k_in(&self.key, self.config.top_k, collection, &mut hits);
        self.hits = hits;
        r.map_err(|e| e.into())
    }

    /// The collection a [`RetrievalScope::Task`] query searches: the one named like
    /// `instruction` (cached: an episode asks with the same instruction every step).
    fn task_collection(&mut self, instruction: &str) -> Result<usize, BoxError> {
        if let Some((name, c)) = &self.task {
            if name == instruction {
                return Ok(*c);
            }
        }
        let names = self.store.collections();
        let c = self.store.collection_index(instruction).ok_or_else(|| {
            let shown: Vec<&str> = names.iter().take(3).map(String::as_str).collect();
            if names.is_empty() {
                "retrieval scope \"task\" needs a store with task collections (this one has none; \
                 rebuild it with python -m wasd_train.retrieval_store)"
                    .to_string()
            } else {
                format!(
                    "instruction {instruction:?} names none of the retrieval store's {} task \
                     collections (e.g. {shown:?})",
                    names.len()
                )
            }
        })?;
        self.task = Some((instruction.to_string(), c));
        Ok(c)
    }

    /// Builds the sequence-level tree over positions `g..H` from the hits; path 0 is the top-1
    /// candidate.
    fn build_paths(&mut self, g: usize, horizon: usize) {
        self.paths.clear();
        let tpa = self.store.tokens_per_action();
        let end = horizon.min(tpa);
        if g >= end || self.hits.is_empty() {
            return;
        }
        // Segments: intersections of the groups with g..end.
        let mut segs: Vec<(usize, usize, bool)> = Vec::new();
        let mut p = g;
        while p < end {
            let grp = group_of(&self.config.groups, p);
            let e = grp.end.min(end);
            segs.push((p, e, grp.exact));
            p = e;
        }
        let k = self.hits.len();
        // Candidate index per segment, lexicographic with candidate 0 first.
        let mut choice = vec![0usize; segs.len()];
        let free: Vec<bool> = segs
            .iter()
            .enumerate()
            .map(|(i, s)| i == 0 || (self.config.cross_combine && !s.2))
            .collect();
        let max_paths = self.config.max_paths.max(1);
        loop {
            // Apply "same candidate as the previous group" to tied segments.
            for i in 1..segs.len() {
                if !free[i] {
                    choice[i] = choice[i - 1];
                }
            }
            let mut path = Vec::with_capacity(end - g);
            for (s, &c) in segs.iter().zip(&choice) {
                let e = self.store.entry(self.hits[c].index).expect("hit in store");
                path.extend_from_slice(&e.tokens[s.0..s.1]);
            }
            self.paths.push(path);
            if self.paths.len() >= max_paths {
                break;
            }
            // Next combination (odometer over the free segments, last fastest).
            let mut i = segs.len();
            loop {
                if i == 0 {
                    return;
                }
                i -= 1;
                if !free[i] {
                    continue;
                }
                choice[i] += 1;
                if choice[i] < k {
                    break;
                }
                choice[i] = 0;
            }
        }
    }
}

impl Drafter for RetrievalDrafter {
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
        self.query(ctx)?;
        if self.hits.is_empty() {
            return Ok(());
        }
        let horizon = ctx.committed.len() + ctx.max_depth;
        self.build_paths(ctx.committed.len(), horizon);
        out.tree = DraftTree::from_paths(ctx.root, &self.paths);
        out.source = ProposalSource::Retrieval;
        out.passes = 0;
        out.similarity = match self.config.skip_feature {
            SkipFeature::None => None,
            SkipFeature::Key => Some(self.hits[0].similarity),
            SkipFeature::LmHead => {
                let e = self.store.entry(self.hits[0].index);
                match (ctx.hidden, e.and_then(|e| e.feature)) {
                    (Some(h), Some(f)) if h.width == f.len() && h.rows() > 0 => {
                        let last = &h.hidden[(h.rows() - 1) * h.width..h.rows() * h.width];
                        Some(cosine(last, f))
                    }
                    _ => None,
                }
            }
        };
        Ok(())
    }

    fn proposes_trees(&self) -> bool {
        self.config.top_k > 1
    }
}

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

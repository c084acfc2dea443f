//! Test doubles: deterministic synthetic targets and drafters, for unit tests, property tests
//! and host-overhead benchmarks. Nothing here is a model; none of it belongs in a deployment.
//!
//! * [`SyntheticTarget`]: `f(context, prefix) -> logits`, a hash of the observation and the
//!   decided tokens, peaked at one token (an action token most of the time, sometimes EOS so
//!   that the "exact match for non-action tokens" rule is exercised).
//! * [`SyntheticDrafter`]: drafts chains or EAGLE-2 trees that are perfect, off by `k` bins,
//!   random, or adversarial (just outside a tolerance, or non-action tokens).
//! * [`NoOpTarget`] / [`NoOpDrafter`]: near-free models for measuring the loop's own cost.

use crate::codec::{ActionCodec, OpenVlaCodec};
use crate::eagle::{Candidate, Eagle2Config, Eagle2Scratch, TreeExpander};
use crate::logits::argmax_rows;
use crate::observation::{Observation, PatchEmbeddings};
use crate::traits::{DraftContext, Drafter, Proposal, ProposalSource, TargetInfo, TargetModel};
use crate::tree::{DraftTree, NodeId};
use crate::BoxError;

mod noop;
pub use noop::{NoOpDrafter, NoOpTarget};

/// EOS id used by the synthetic models (Llama's `</s>`).
pub const EOS: u32 = 2;

/// SplitMix64 step: a small, seedable, dependency-free generator.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn mix(h: u64, v: u64) -> u64 {
    let mut s = h ^ v.wrapping_mul(0x100_0000_01B3);
    splitmix64(&mut s)
}

/// Hash of an observation (instruction and pixels): the synthetic models' "context".
pub fn context_seed(obs: &Observation<'_>) -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    for b in obs
        .instruction
        .bytes()
        .chain(obs.image.data.iter().copied())
    {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    mix(h, obs.step as u64)
}

/// The synthetic target's function `f(context, prefix) -> greedy token`, shared with drafters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticFn {
    /// Model seed.
    pub seed: u64,
    /// Codec vocabulary base; action tokens are `base - 256 .. base`.
    pub vocab_base: u32,
    /// One in `eos_one_in` references is EOS instead of an action token (0 = never).
    pub eos_one_in: u64,
    /// Consecutive references differ by at most this many bins (smooth "trajectories"); 0
    /// means independent uniform tokens.
    pub max_step: u32,
}

impl SyntheticFn {
    /// Lowest action token.
    pub fn first_action(&self) -> u32 {
        self.vocab_base - 256
    }

    /// The greedy token after `prefix` (decided tokens of this action) in `context`.
    pub fn reference(&self, context: u64, prefix: &[u32]) -> u32 {
        let mut h = mix(self.seed, context);
        for &t in prefix {
            h = mix(h, t as u64);
        }
        let r = splitmix64(&mut h);
        if self.eos_one_in > 0 && r.is_multiple_of(self.eos_one_in) {
            return EOS;
        }
        let lo = self.first_action();
        match (self.max_step, prefix.last()) {
            (s, Some(&prev)) if s > 0 && prev >= lo && prev < self.vocab_base => {
                let delta = (r >> 8) % (2 * s as u64 + 1);
                let v = prev as i64 + delta as i64 - s as i64;
                v.clamp(lo as i64, self.vocab_base as i64 - 1) as u32
            }
            _ => lo + ((r >> 8) % 256) as u32,
        }
    }
}

/// A deterministic synthetic target: logits peaked at [`SyntheticFn::reference`].
#[derive(Debug, Clone)]
pub struct SyntheticTarget {
    /// The function it computes.
    pub f: SyntheticFn,
    /// Logit width (vocab base plus padding rows, like OpenVLA's padded embedding).
    pub vocab_size: usize,
    /// Whether it scores branching trees.
    pub supports_trees: bool,
    /// Make the logits of the `n`-th target pass (1 = prefill) NaN, to test error handling.
    pub nan_on_pass: Option<u32>,
    context: u64,
    prefix: Vec<u32>,
    passes: u32,
    logits: Vec<f32>,
    scored: DraftTree,
    /// The last scored tree came from `prefill_scoring` (its root has no cache row).
    scored_in_prefill: bool,
    scratch_path: Vec<NodeId>,
}

impl SyntheticTarget {
    /// A synthetic target over vocabulary base `vocab_base` (+ 64 padding rows).
    pub fn new(seed: u64, vocab_base: u32) -> Self {
        SyntheticTarget {
            f: SyntheticFn {
                seed,
                vocab_base,
                eos_one_in: 16,
                max_step: 0,
            },
            vocab_size: vocab_base as usize + 64,
            supports_trees: true,
            nan_on_pass: None,
            context: 0,
            prefix: Vec::new(),
            passes: 0,
            logits: Vec::new(),
            scored: DraftTree::new(0),
            scored_in_prefill: false,
            scratch_path: Vec::new(),
        }
    }

    /// The codec matching this target's vocabulary base.
    pub fn codec(&self) -> OpenVlaCodec {
        OpenVlaCodec::new(self.f.vocab_base, 256, 7).expect("valid synthetic codec")
    }

    /// Target passes run so far (prefill included).
    pub fn passes(&self) -> u32 {
        self.passes
    }

    /// Tokens in the cache after the prefill (this action's decided tokens).
    pub fn cached(&self) -> &[u32] {
        &self.prefix
    }

    /// The autoregressive greedy action for an observation, computed directly from `f`.
    pub fn greedy_action(&self, obs: &Observation<'_>, horizon: usize) -> Vec<u32> {
        let ctx = context_seed(obs);
        let mut toks = Vec::with_capacity(horizon);
        while toks.len() < horizon {
            toks.push(self.f.reference(ctx, &toks));
        }
        toks
    }

    fn write_row(&mut self, peak: u32) {
        let v = self.vocab_size;
        let start = self.logits.len();
        self.logits.resize(start + v, 0.0);
        let nan = self.nan_on_pass == Some(self.passes);
        for (i, x) in self.logits[start..].iter_mut().enumerate() {
            *x = if nan {
                f32::NAN
            } else if i as u32 == peak {
                4.0
            } else {
                -(i.abs_diff(peak as usize) as f32) * 1e-3
            };
        }
    }
}

impl TargetModel for SyntheticTarget {
    fn info(&self) -> TargetInfo {
        TargetInfo {
            vocab_size: self.vocab_size,
            supports_trees: self.supports_trees,
            exposes_hidden: false,
        }
    }

    fn encode_image(&mut self, obs: &Observation<'_>) -> Result<PatchEmbeddings, BoxError> {
        Ok(PatchEmbeddings {
            grid: (2, 2),
            width: 2,
            data: obs.image.data.iter().take(8).map(|&b| b as f32).collect(),
        })
    }

    fn prefill(&mut self, obs: &Observation<'_>, _p: &PatchEmbeddings) -> Result<u32, BoxError> {
        self.context = context_seed(obs);
        self.prefix.clear();
        self.passes += 1;
        self.logits.clear();
        let peak = self.f.reference(self.context, &[]);
        self.write_row(peak);
        let mut out = Vec::new();
        argmax_rows(&self.logits, self.vocab_size, &mut out)?;
        Ok(out[0])
    }

    fn score(&mut self, tree: &DraftTree, target_next: &mut Vec<u32>) -> Result<(), BoxError> {
        if !self.supports_trees && !tree.is_chain() {
            return Err("synthetic target configured for chains only".into());
        }
        self.passes += 1;
        self.logits.clear();
        let base = self.prefix.len();
        let mut ctx = std::mem::take(&mut self.prefix);
        let mut path = std::mem::take(&mut self.scratch_path);
        for n in 0..tree.len() {
            tree.path_to(n, &mut path);
            ctx.truncate(base);
            ctx.extend(path.iter().map(|&i| tree.token(i)));
            let peak = self.f.reference(self.context, &ctx);
            self.write_row(peak);
        }
        ctx.truncate(base);
        self.prefix = ctx;
        self.scratch_path = path;
        self.scored = tree.clone();
        self.scored_in_prefill = false;
        argmax_rows(&self.logits, self.vocab_size, target_next)?;
        Ok(())
    }

    fn supports_prefill_drafts(&self) -> bool {
        true
    }

    fn prefill_scoring(
        &mut self,
        obs: &Observation<'_>,
        _p: &PatchEmbeddings,
        tree: &DraftTree,
        target_next: &mut Vec<u32>,
    ) -> Result<(), BoxError> {
        if !self.supports_trees && !tree.is_chain() {
            return Err("synthetic target configured for chains only".into());
        }
        self.context = context_seed(obs);
        self.prefix.clear();
        self.passes += 1;
        self.logits.clear();
        let mut path = std::mem::take(&mut self.scratch_path);
        let mut ctx = Vec::new();
        for n in 0..tree.len() {
            tree.path_to(n, &mut path);
            ctx.clear();
            ctx.extend(path[1..].iter().map(|&i| tree.token(i)));
            let peak = self.f.reference(self.context, &ctx);
            self.write_row(peak);
        }
        self.scratch_path = path;
        self.scored = tree.clone();
        self.scored_in_prefill = true;
        argmax_rows(&self.logits, self.vocab_size, target_next)?;
        Ok(())
    }

    fn commit(&mut self, kept: &[NodeId]) -> Result<(), BoxError> {
        if kept.first() != Some(&0) {
            return Err("a commit must start at the root".into());
        }
        for w in kept.windows(2) {
            if self.scored.parent(w[1]) != Some(w[0]) {
                return Err(format!("nodes {} -> {} are not a path", w[0], w[1]).into());
            }
        }
        // After a prefill draft the root stands for the prompt's end: only its path is kept.
        let skip = usize::from(std::mem::take(&mut self.scored_in_prefill));
        self.prefix
            .extend(kept[skip..].iter().map(|&n| self.scored.token(n)));
        Ok(())
    }

    fn last_logits(&self) -> Option<&[f32]> {
        Some(&self.logits)
    }
}

/// How a [`SyntheticDrafter`] chooses its top token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DraftBehavior {
    /// Always the target's token.
    Perfect,
    /// The target's token shifted by `k` bins (clamped to the action range).
    OffBy(i32),
    /// Uniformly random action tokens from a seeded generator.
    Random(u64),
    /// Tokens chosen to sit exactly `rho + 1` bins away from the target's, or EOS where the
    /// target wants an action token, alternating: the worst case for a tolerance of `rho`.
    Adversarial(u32),
}

/// Chain (linear) or EAGLE-2 tree drafting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DraftShape {
    /// `gamma` tokens in a chain.
    Chain(usize),
    /// An EAGLE-2 dynamic tree.
    Tree(Eagle2Config),
}

/// A synthetic drafter that knows the target's function and distorts it on purpose.
#[derive(Debug, Clone)]
pub struct SyntheticDrafter {
    f: SyntheticFn,
    behavior: DraftBehavior,
    shape: DraftShape,
    rng: u64,
    calls: u64,
    scratch: Eagle2Scratch,
    buf: Vec<u32>,
    pool_path: Vec<NodeId>,
}

impl SyntheticDrafter {
    /// A drafter for `target`'s function.
    pub fn new(target: &SyntheticTarget, behavior: DraftBehavior, shape: DraftShape) -> Self {
        let rng = match behavior {
            DraftBehavior::Random(s) => s,
            _ => 0,
        };
        SyntheticDrafter {
            f: target.f,
            behavior,
            shape,
            rng,
            calls: 0,
            scratch: Eagle2Scratch::default(),
            buf: Vec::new(),
            pool_path: Vec::new(),
        }
    }

    fn choose(&mut self, context: u64, prefix: &[u32], rank: usize) -> u32 {
        let lo = self.f.first_action() as i64;
        let hi = self.f.vocab_base as i64 - 1;
        let r = self.f.reference(context, prefix);
        let is_action = r as i64 >= lo;
        let top = match self.behavior {
            DraftBehavior::Perfect => r,
            DraftBehavior::OffBy(k) => {
                if is_action {
                    (r as i64 + k as i64).clamp(lo, hi) as u32
                } else {
                    (lo + k.unsigned_abs() as i64).min(hi) as u32
                }
            }
            DraftBehavior::Random(_) => (lo + (splitmix64(&mut self.rng) % 256) as i64) as u32,
            DraftBehavior::Adversarial(rho) => {
                self.calls += 1;
                if !is_action {
                    lo as u32
                } else if self.calls.is_multiple_of(3) {
                    EOS
                } else {
                    let up = r as i64 + rho as i64 + 1;
                    let down = r as i64 - rho as i64 - 1;
                    if (self.calls.is_multiple_of(2) && up <= hi) || down < lo {
                        up.min(hi) as u32
                    } else {
                        down as u32
                    }
                }
            }
        };
        if rank == 0 {
            return top;
        }
        // Lower ranks: the target's own token first (so trees can recover), then others.
        if rank == 1 && top != r {
            return r;
        }
        let mut h = mix(context, rank as u64 ^ (prefix.len() as u64) << 32);
        for &t in prefix {
            h = mix(h, t as u64);
        }
        (lo + (splitmix64(&mut h) % 256) as i64) as u32
    }
}

struct SynthExpander<'a> {
    d: &'a mut SyntheticDrafter,
    context: u64,
    committed: &'a [u32],
}

impl TreeExpander for SynthExpander<'_> {
    fn expand(
        &mut self,
        pool: &DraftTree,
        frontier: &[NodeId],
        k: usize,
        out: &mut Vec<Candidate>,
    ) -> Result<(), BoxError> {
        for &node in frontier {
            pool.path_to(node, &mut self.d.pool_path);
            let mut prefix = self.committed.to_vec();
            prefix.extend(self.d.pool_path[1..].iter().map(|&n| pool.token(n)));
            let start = out.len();
            let mut rank = 0;
            while out.len() - start < k {
                let t = self.d.choose(self.context, &prefix, rank);
                rank += 1;
                if out[start..].iter().any(|c| c.token == t) && rank < 4 * k + 8 {
                    continue;
                }
                let n = out.len() - start;
                out.push(Candidate {
                    token: t,
                    logp: -0.3 * (n as f32 + 1.0),
                });
            }
        }
        Ok(())
    }
}

impl Drafter for SyntheticDrafter {
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
        let context = context_seed(ctx.observation);
        out.source = ProposalSource::Drafter;
        match self.shape {
            DraftShape::Chain(gamma) => {
                let mut prefix = std::mem::take(&mut self.buf);
                prefix.clear();
                prefix.extend_from_slice(ctx.committed);
                for _ in 0..gamma.min(ctx.max_depth) {
                    let t = self.choose(context, &prefix, 0);
                    out.tree.extend_chain(&[t]);
                    prefix.push(t);
                }
                self.buf = prefix;
                out.passes = gamma.min(ctx.max_depth) as u32;
            }
            DraftShape::Tree(cfg) => {
                let mut scratch = std::mem::take(&mut self.scratch);
                let mut tree = std::mem::replace(&mut out.tree, DraftTree::new(ctx.root));
                let passes = cfg.build(
                    ctx.root,
                    ctx.max_depth,
                    &mut SynthExpander {
                        d: self,
                        context,
                        committed: ctx.committed,
                    },
                    &mut scratch,
                    &mut tree,
                )?;
                out.tree = tree;
                self.scratch = scratch;
                out.passes = passes as u32;
            }
        }
        Ok(())
    }

    fn proposes_trees(&self) -> bool {
        matches!(self.shape, DraftShape::Tree(_))
    }
}

/// A fixed observation for tests: an `h x w` RGB image filled from `seed`.
pub fn test_image(seed: u64, h: usize, w: usize) -> Vec<u8> {
    let mut s = seed;
    (0..h * w * 3)
        .map(|_| (splitmix64(&mut s) & 0xFF) as u8)
        .collect()
}

/// Checks the invariants every action must satisfy against a synthetic target's function:
/// `H` tokens, corrections equal the reference, accepted drafts within `rho` (exact when either
/// token is not an action token). Returns a description of the first violation.
pub fn check_action_against(
    f: &SyntheticFn,
    codec: &dyn ActionCodec,
    obs: &Observation<'_>,
    tokens: &[u32],
    sources: &[crate::stats::TokenSource],
    rho: f64,
) -> Result<(), String> {
    use crate::stats::TokenSource;
    if tokens.len() != codec.tokens_per_action() || sources.len() != tokens.len() {
        return Err(format!(
            "{} tokens / {} sources",
            tokens.len(),
            sources.len()
        ));
    }
    let ctx = context_seed(obs);
    for k in 0..tokens.len() {
        let r = f.reference(ctx, &tokens[..k]);
        let t = tokens[k];
        match sources[k] {
            TokenSource::Target if t != r => {
                return Err(format!(
                    "target token {t} at {k} differs from reference {r}"
                ))
            }
            TokenSource::Draft => {
                let ok = match codec.distance(&tokens[..k], t, r) {
                    Some(d) => d <= rho,
                    None => t == r,
                };
                if !ok {
                    return Err(format!("draft token {t} at {k} too far from reference {r}"));
                }
            }
            _ => {}
        }
    }
    Ok(())
}

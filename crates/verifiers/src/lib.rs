//! # wasd-verifiers
//!
//! Verifier plug-ins for the wasd speculative loop. Each is a pure decision over the draft tree,
//! the target's greedy token after every node, and the codec's token distance:
//!
//! * [`Exact`]: lossless greedy matching; with any drafter the output equals autoregressive
//!   greedy decoding token for token.
//! * [`Rho`]: Spec-VLA relaxed acceptance (spec `docs/specs/verifiers.md` §1): a draft token is accepted
//!   when its distance to the target's token is at most `rho` in the codec's unit (bins for
//!   OpenVLA-style ordered bins; decoded-action distance for codebooks). When either token is
//!   not an action token the two must be equal. The longest accepted root-to-leaf prefix wins,
//!   the first such path on ties; the target's token after the accepted prefix replaces the
//!   first rejected draft; decoding stops hard at `H` tokens. **Lossy for `rho > 0`.**
//!
//! * [`Kerv`]: KERV (spec §2) — Spec-VLA rounds with a per-step threshold policy (kinematic
//!   variability or the released code's time schedule) and Kalman-filter completion of the
//!   action after the first token error on KF-eligible steps ([`kerv`], [`kalman`]). Lossy.
//! * [`HeiSd`]: HeiSD (spec §3) — sequence-wise (group-granular) acceptance of retrieval
//!   drafts with verify-skip, strict token-level verification of drafter drafts; with
//!   [`RetrievalDrafter`] over a [`RetrievalStore`] and the [`HybridDrafter`] that picks the
//!   mode from the kinematic fused metric ([`heisd`], [`retrieval`], [`kinematics`]). Lossy.
//!
//! Every parameter sits in a plain, serde-derivable config struct whose `Default` is the spec's
//! default ([`KervConfig`], [`HeiSdConfig`], [`RetrievalConfig`], [`HybridConfig`]).
//!
//! [`longest_accepted_path`] is the shared tree walk, usable by downstream verifiers.

pub mod drafters;
pub mod heisd;
pub mod kalman;
pub mod kerv;
pub mod kinematics;
mod prefix;
pub mod retrieval;

pub use heisd::{
    Aggregator, DraftMode, HeiSd, HeiSdConfig, HybridConfig, HybridDrafter, KeySource,
    RetrievalConfig, RetrievalDrafter, RetrievalScope, SkipFeature, TokenGroup, VerifySkipConfig,
};
pub use kalman::{KalmanConfig, ScalarKalman};
pub use kerv::{
    Kerv, KervConfig, KfAlignment, KfCadence, KinematicThreshold, ScheduleThreshold,
    ThresholdPolicy,
};
pub use kinematics::{
    window_statistics, FusedMetric, FusedMetricConfig, NormRange, WindowStatistics,
};
pub use prefix::{longest_accepted_path, AcceptedPath};
pub use retrieval::{
    Hit, RetrievalEntry, RetrievalError, RetrievalStore, MAX_COLLECTION_NAME, VERSION_COLLECTIONS,
};

use wasd_spec_loop::{Tail, Verdict, Verifier, VerifyInput};

/// Turns an accepted path into a verdict: cap at the horizon, then first-rejection replacement.
pub fn verdict_from_path(input: &VerifyInput<'_>, best: AcceptedPath) -> Verdict {
    let ctx = &input.ctx;
    let accepted = best.accepted.min(ctx.remaining());
    let tail = if ctx.decided() + accepted >= ctx.horizon {
        Tail::Complete
    } else {
        let tree = input.tree();
        let node = tree.ancestor_at_depth(best.leaf, accepted);
        let refs = input
            .target_next
            .expect("acceptance by comparison needs the target pass");
        Tail::Correction(refs[node])
    };
    Verdict {
        path: best.path,
        accepted,
        tail,
    }
}

/// Exact greedy matching: accept a draft token only when it equals the target's.
#[derive(Debug, Clone, Copy, Default)]
pub struct Exact;

impl Verifier for Exact {
    fn name(&self) -> &str {
        "exact"
    }

    fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict {
        let best = longest_accepted_path(input, |_prefix, draft, target| draft == target);
        verdict_from_path(input, best)
    }

    fn is_lossless(&self) -> bool {
        true
    }
    fn allows_prefill_drafts(&self) -> bool {
        true
    }
}

/// Spec-VLA relaxed acceptance with tolerance `rho` (see the crate docs).
#[derive(Debug, Clone)]
pub struct Rho {
    rho: f64,
    name: String,
}

impl Rho {
    /// A verifier accepting drafts within `rho` of the target's token (in the codec's unit).
    /// Negative or NaN tolerances are treated as 0.
    pub fn new(rho: f64) -> Self {
        let rho = if rho.is_nan() { 0.0 } else { rho.max(0.0) };
        Rho {
            rho,
            name: format!("rho={rho}"),
        }
    }

    /// The tolerance.
    pub fn rho(&self) -> f64 {
        self.rho
    }

    /// Does `draft` pass against `target` for position `prefix.len()`?
    #[inline]
    pub fn accepts(
        codec: &dyn wasd_spec_loop::ActionCodec,
        rho: f64,
        prefix: &[u32],
        draft: u32,
        target: u32,
    ) -> bool {
        match codec.distance(prefix, draft, target) {
            Some(d) => d <= rho,
            None => draft == target,
        }
    }
}

impl Verifier for Rho {
    fn name(&self) -> &str {
        &self.name
    }

    fn verify(&mut self, input: &VerifyInput<'_>) -> Verdict {
        let codec = input.ctx.codec;
        let rho = self.rho;
        let best = longest_accepted_path(input, |prefix, draft, target| {
            Rho::accepts(codec, rho, prefix, draft, target)
        });
        verdict_from_path(input, best)
    }

    /// Lossless only at `rho = 0` (for codecs whose distance is zero only between equal tokens,
    /// as bin distance is).
    fn is_lossless(&self) -> bool {
        self.rho == 0.0
    }
    fn allows_prefill_drafts(&self) -> bool {
        true
    }
}

//! `wasd bench --agreement`: a measuring instrument for lossless speculation.
//!
//! Every drafter of a lossless chain config is wrapped in an [`AgreeingDrafter`]. The wrapper
//! always runs the real drafter (so the draft costs what it costs) and counts how often its
//! proposal equals the token the config's own AR reference decoded for that frame at that action
//! position, given a correct draft prefix (*native agreement*). With imposed rates it then
//! rewrites the proposal: at action position `p` the draft is the reference's token with
//! probability `rates[p - 1]` (a seeded hash of the frame and the position, so the same frame
//! gets the same outcome in every pass and every run) and a different token otherwise. Exact
//! verification still decides every token, so actions stay identical to AR (the bench's
//! "tokens differing" column checks it); only the acceptance is set.
//!
//! This lets a benchmark hold acceptance at a measured rate while the target changes, e.g. for
//! random-weight targets of growing size whose own drafters agree with nothing
//! (`scripts/scaling-study.sh`). It is not a decoding method: a config never loads it.

use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

use wasd_spec_loop::{
    BoxError, DraftContext, DraftTree, Drafter, EpisodeState, Observation, Proposal,
};

/// What `--agreement` asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum AgreementMode {
    /// Count the real drafter's agreement; leave its proposals as they are.
    Native,
    /// Replace proposals so that position `p` (1-based action position) agrees with probability
    /// `rates[p - 1]`.
    Imposed(Vec<f64>),
}

impl AgreementMode {
    /// Parses `native` or a comma list of probabilities in [0, 1].
    pub fn parse(s: &str) -> Result<AgreementMode, String> {
        if s.trim() == "native" {
            return Ok(AgreementMode::Native);
        }
        let rates = s
            .split(',')
            .map(|x| {
                let r: f64 = x
                    .trim()
                    .parse()
                    .map_err(|_| format!("`{x}` is not a probability"))?;
                if (0.0..=1.0).contains(&r) {
                    Ok(r)
                } else {
                    Err(format!("agreement rate {r} is outside [0, 1]"))
                }
            })
            .collect::<Result<Vec<f64>, String>>()?;
        if rates.is_empty() {
            return Err("--agreement needs `native` or at least one rate".into());
        }
        Ok(AgreementMode::Imposed(rates))
    }
}

/// The AR reference's tokens of every recorded frame, by [`frame_key`].
#[derive(Debug, Default)]
pub struct ReferenceTokens {
    by_frame: HashMap<u64, Vec<u32>>,
}

impl ReferenceTokens {
    /// Records the reference's tokens for one observation.
    pub fn insert(&mut self, obs: &Observation<'_>, tokens: Vec<u32>) {
        self.by_frame.insert(frame_key(obs), tokens);
    }
}

/// A stable key of everything a policy reads from an observation.
pub fn frame_key(obs: &Observation<'_>) -> u64 {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    obs.instruction.hash(&mut h);
    obs.step.hash(&mut h);
    (obs.image.height, obs.image.width, obs.image.channels).hash(&mut h);
    obs.image.data.hash(&mut h);
    for x in obs.proprio {
        x.to_bits().hash(&mut h);
    }
    h.finish()
}

/// Drafted and agreeing counts per action position (index = position).
#[derive(Debug, Default, Clone)]
pub struct AgreementCounts {
    /// The real drafter's proposals.
    pub native: PositionCounts,
    /// The proposals handed to the verifier (equal to `native` without imposed rates).
    pub delivered: PositionCounts,
}

/// Per action position: drafts with a correct prefix, and how many of them were correct.
#[derive(Debug, Default, Clone)]
pub struct PositionCounts {
    /// Drafts at the position whose prefix was correct.
    pub drafted: Vec<u64>,
    /// Of those, drafts equal to the reference's token.
    pub agreed: Vec<u64>,
}

impl PositionCounts {
    fn count(&mut self, from: usize, drafts: &[u32], truth: &[u32]) {
        for (j, &tok) in drafts.iter().enumerate() {
            let p = from + j;
            if p >= truth.len() {
                break;
            }
            if self.drafted.len() <= p {
                self.drafted.resize(p + 1, 0);
                self.agreed.resize(p + 1, 0);
            }
            self.drafted[p] += 1;
            if tok != truth[p] {
                break;
            }
            self.agreed[p] += 1;
        }
    }

    /// Agreement per action position 1.. (NaN where nothing was drafted).
    pub fn rates(&self, horizon: usize) -> Vec<f64> {
        (1..horizon)
            .map(|p| match (self.drafted.get(p), self.agreed.get(p)) {
                (Some(&d), Some(&a)) if d > 0 => a as f64 / d as f64,
                _ => f64::NAN,
            })
            .collect()
    }
}

/// A real drafter whose proposals are counted against, and optionally replaced by, the AR
/// reference's tokens (module docs).
pub struct AgreeingDrafter {
    inner: Box<dyn Drafter + Send>,
    reference: Arc<ReferenceTokens>,
    rates: Option<Vec<f64>>,
    seed: u64,
    counts: Arc<Mutex<AgreementCounts>>,
    vocab: u32,
}

impl AgreeingDrafter {
    /// Wraps `inner`; `counts` is shared with the bench, which reads it after the run.
    pub fn new(
        inner: Box<dyn Drafter + Send>,
        reference: Arc<ReferenceTokens>,
        mode: &AgreementMode,
        seed: u64,
        vocab: usize,
        counts: Arc<Mutex<AgreementCounts>>,
    ) -> Self {
        let rates = match mode {
            AgreementMode::Native => None,
            AgreementMode::Imposed(r) => Some(r.clone()),
        };
        AgreeingDrafter {
            inner,
            reference,
            rates,
            seed,
            counts,
            vocab: vocab as u32,
        }
    }

    /// The imposed draft at position `p` for the frame `key`.
    fn imposed(&self, rates: &[f64], key: u64, p: usize, truth: u32) -> u32 {
        let rate = rates.get(p - 1).or(rates.last()).copied().unwrap_or(0.0);
        if unit_interval(key ^ self.seed.rotate_left(17), p as u64) < rate {
            truth
        } else if truth + 1 < self.vocab {
            truth + 1
        } else {
            truth - 1
        }
    }
}

/// A uniform number in [0, 1) from `(key, p)` (SplitMix64 finalizer).
fn unit_interval(key: u64, p: u64) -> f64 {
    let mut z = key.wrapping_add(p.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

impl Drafter for AgreeingDrafter {
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
        self.inner.propose(ctx, out)?;
        if !out.tree.is_chain() {
            return Err("--agreement applies to chain drafts only".into());
        }
        let key = frame_key(ctx.observation);
        let truth = self.reference.by_frame.get(&key).ok_or(
            "--agreement: this frame has no AR reference tokens (the reference decodes every \
             recorded frame first)",
        )?;
        let from = ctx.committed.len();
        let native: Vec<u32> = out.tree.tokens()[1..].to_vec();
        let delivered: Vec<u32> = match &self.rates {
            None => native.clone(),
            Some(rates) => (0..native.len())
                .map(|j| {
                    let p = from + j;
                    truth
                        .get(p)
                        .map_or(native[j], |&t| self.imposed(rates, key, p, t))
                })
                .collect(),
        };
        if let Ok(mut c) = self.counts.lock() {
            c.native.count(from, &native, truth);
            c.delivered.count(from, &delivered, truth);
        }
        if delivered != native {
            out.tree = DraftTree::chain(ctx.root, &delivered);
            out.logp.clear();
        }
        Ok(())
    }

    fn proposes_trees(&self) -> bool {
        self.inner.proposes_trees()
    }

    fn vocab_size(&self) -> Option<usize> {
        self.inner.vocab_size()
    }

    fn commit(&mut self, accepted: &[u32], tail: &[u32]) {
        self.inner.commit(accepted, tail)
    }

    fn end_action(&mut self, tokens: &[u32], action: &[f64]) {
        self.inner.end_action(tokens, action)
    }

    fn reset(&mut self) {
        self.inner.reset()
    }

    fn reset_episode(&mut self) {
        self.inner.reset_episode()
    }

    fn has_episode_state(&self) -> bool {
        self.inner.has_episode_state()
    }

    fn take_episode(&mut self) -> Option<EpisodeState> {
        self.inner.take_episode()
    }

    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        self.inner.restore_episode(state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_and_bad_rates_are_refused() {
        assert_eq!(AgreementMode::parse("native"), Ok(AgreementMode::Native));
        assert_eq!(
            AgreementMode::parse("0.9, 0.5"),
            Ok(AgreementMode::Imposed(vec![0.9, 0.5]))
        );
        assert!(AgreementMode::parse("1.5").is_err());
        assert!(AgreementMode::parse("x").is_err());
    }

    #[test]
    fn counts_stop_at_the_first_wrong_draft() {
        let mut c = PositionCounts::default();
        // drafts for positions 2, 3, 4; the reference has 7 tokens
        c.count(2, &[12, 99, 14], &[10, 11, 12, 13, 14, 15, 16]);
        assert_eq!(c.drafted, vec![0, 0, 1, 1]);
        assert_eq!(c.agreed, vec![0, 0, 1, 0]);
        let r = c.rates(7);
        assert!(r[0].is_nan());
        assert_eq!((r[1], r[2]), (1.0, 0.0));
    }

    #[test]
    fn imposed_rates_are_met_on_average_and_repeat_per_frame() {
        let counts = Arc::new(Mutex::new(AgreementCounts::default()));
        let d = AgreeingDrafter {
            inner: Box::new(wasd_spec_loop::NoDrafter),
            reference: Arc::new(ReferenceTokens::default()),
            rates: None,
            seed: 3,
            counts,
            vocab: 512,
        };
        let rates = [0.8, 0.3];
        let n = 20_000u64;
        let hits = |p: usize| {
            (0..n)
                .filter(|&k| d.imposed(&rates, k, p, 300) == 300)
                .count() as f64
                / n as f64
        };
        assert!((hits(1) - 0.8).abs() < 0.02, "{}", hits(1));
        assert!((hits(2) - 0.3).abs() < 0.02, "{}", hits(2));
        // beyond the list: the last rate
        assert!((hits(5) - 0.3).abs() < 0.02, "{}", hits(5));
        assert_eq!(d.imposed(&rates, 7, 1, 300), d.imposed(&rates, 7, 1, 300));
        // a wrong draft is another valid token
        assert_eq!(d.imposed(&[0.0], 7, 1, 511), 510);
        assert_eq!(d.imposed(&[0.0], 7, 1, 300), 301);
    }
}

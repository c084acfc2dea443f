//! Near-free test doubles for measuring the loop's own overhead: [`NoOpTarget`] and
//! [`NoOpDrafter`].

use crate::codec::OpenVlaCodec;
use crate::eagle::{Candidate, Eagle2Config, Eagle2Scratch, TreeExpander};
use crate::observation::{Observation, PatchEmbeddings};
use crate::traits::{DraftContext, Drafter, Proposal, ProposalSource, TargetInfo, TargetModel};
use crate::tree::{DraftTree, NodeId};
use crate::BoxError;

/// A target that costs (almost) nothing: the reference after a node is `token + 1`, except at
/// depth `disagree_at_depth` where it is `token + 2`, so a [`NoOpDrafter`] gets partial
/// acceptance and several rounds per action. For measuring the loop's own overhead.
#[derive(Debug, Clone)]
pub struct NoOpTarget {
    /// Logit width reported.
    pub vocab_size: usize,
    /// Depth (within a round) at which the reference stops following the drafter's top chain.
    pub disagree_at_depth: usize,
    /// First token returned by prefill.
    pub first_token: u32,
    lo: u32,
    hi: u32,
}

impl NoOpTarget {
    /// A no-op target whose references stay within the codec's action range.
    pub fn new(codec: &OpenVlaCodec, disagree_at_depth: usize) -> Self {
        NoOpTarget {
            vocab_size: codec.vocab_base() as usize + 64,
            disagree_at_depth,
            first_token: codec.first_action_token() + 10,
            lo: codec.first_action_token(),
            hi: codec.last_action_token(),
        }
    }

    fn next(&self, token: u32, step: u32) -> u32 {
        let t = token.saturating_add(step);
        if t > self.hi {
            self.lo
        } else {
            t.max(self.lo)
        }
    }
}

impl TargetModel for NoOpTarget {
    fn info(&self) -> TargetInfo {
        TargetInfo {
            vocab_size: self.vocab_size,
            supports_trees: true,
            exposes_hidden: false,
        }
    }
    fn encode_image(&mut self, _obs: &Observation<'_>) -> Result<PatchEmbeddings, BoxError> {
        Ok(PatchEmbeddings::default())
    }
    fn prefill(&mut self, _obs: &Observation<'_>, _p: &PatchEmbeddings) -> Result<u32, BoxError> {
        Ok(self.first_token)
    }
    fn score(&mut self, tree: &DraftTree, target_next: &mut Vec<u32>) -> Result<(), BoxError> {
        target_next.clear();
        for n in 0..tree.len() {
            let step = if tree.depth(n) + 1 == self.disagree_at_depth {
                40
            } else {
                1
            };
            target_next.push(self.next(tree.token(n), step));
        }
        Ok(())
    }
    fn commit(&mut self, _kept: &[NodeId]) -> Result<(), BoxError> {
        Ok(())
    }
}

/// A drafter that costs (almost) nothing: EAGLE-2 trees whose top child of token `t` is `t + 1`.
#[derive(Debug, Clone, Default)]
pub struct NoOpDrafter {
    /// Tree settings.
    pub config: Eagle2Config,
    scratch: Eagle2Scratch,
}

impl NoOpDrafter {
    /// A no-op drafter building trees with `config`.
    pub fn new(config: Eagle2Config) -> Self {
        NoOpDrafter {
            config,
            scratch: Eagle2Scratch::default(),
        }
    }
}

struct NoOpExpander;

impl TreeExpander for NoOpExpander {
    fn expand(
        &mut self,
        pool: &DraftTree,
        frontier: &[NodeId],
        k: usize,
        out: &mut Vec<Candidate>,
    ) -> Result<(), BoxError> {
        for &n in frontier {
            let t = pool.token(n);
            for r in 0..k {
                out.push(Candidate {
                    token: t.wrapping_add(1 + r as u32) % 60_000,
                    logp: -0.25 * (r as f32 + 1.0),
                });
            }
        }
        Ok(())
    }
}

impl Drafter for NoOpDrafter {
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
        out.source = ProposalSource::Drafter;
        out.passes = self.config.build(
            ctx.root,
            ctx.max_depth,
            &mut NoOpExpander,
            &mut self.scratch,
            &mut out.tree,
        )? as u32;
        Ok(())
    }
    fn proposes_trees(&self) -> bool {
        true
    }
}

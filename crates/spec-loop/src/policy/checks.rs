//! Validation of what the plug-ins return: tokens, proposals, target outputs and verdicts.

use super::{Policy, SpecError};
use crate::traits::{Drafter, Tail, TargetModel, Verdict, Verifier, WorldBias};
use crate::tree::NodeId;

impl<T, D, V, W> Policy<T, D, V, W>
where
    T: TargetModel,
    D: Drafter,
    V: Verifier,
    W: WorldBias,
{
    pub(super) fn check_token(&self, t: u32, what: &str) -> Result<(), SpecError> {
        if (t as usize) < self.vocab {
            Ok(())
        } else {
            Err(SpecError::InvalidTargetOutput(format!(
                "{what} token {t} is outside the vocabulary ({})",
                self.vocab
            )))
        }
    }

    pub(super) fn check_proposal(&mut self, root: u32, remaining: usize) -> Result<(), SpecError> {
        let tree = &mut self.proposal.tree;
        if tree.root() != root {
            return Err(SpecError::InvalidProposal(format!(
                "the tree's root is {} but the last decided token is {root}",
                tree.root()
            )));
        }
        // A drafter may look further ahead than the action allows; deeper nodes are useless.
        tree.truncate_depth(remaining);
        if let Some(&bad) = tree.tokens().iter().find(|&&t| t as usize >= self.vocab) {
            return Err(SpecError::InvalidProposal(format!(
                "draft token {bad} is outside the target vocabulary ({})",
                self.vocab
            )));
        }
        if !self.target.info().supports_trees && !tree.is_chain() {
            return Err(SpecError::InvalidProposal(
                "a branching tree was proposed but the target only scores chains".into(),
            ));
        }
        Ok(())
    }

    pub(super) fn check_target_next(&self) -> Result<(), SpecError> {
        let n = self.proposal.tree.len();
        if self.target_next.len() != n {
            return Err(SpecError::InvalidTargetOutput(format!(
                "{} reference tokens for {n} tree nodes",
                self.target_next.len()
            )));
        }
        if let Some(&bad) = self.target_next.iter().find(|&&t| t as usize >= self.vocab) {
            return Err(SpecError::InvalidTargetOutput(format!(
                "reference token {bad} is outside the vocabulary ({})",
                self.vocab
            )));
        }
        Ok(())
    }

    /// Validates a verdict; returns the deepest accepted node.
    pub(super) fn check_verdict(
        &self,
        v: &Verdict,
        decided: usize,
        horizon: usize,
        with_target: bool,
    ) -> Result<NodeId, SpecError> {
        let bad = |reason: String| SpecError::InvalidVerdict {
            name: self.verifier.name().to_string(),
            reason,
        };
        let tree = &self.proposal.tree;
        let leaf = tree
            .leaves()
            .nth(v.path)
            .ok_or_else(|| bad(format!("path {} of {}", v.path, tree.num_leaves())))?;
        if v.accepted > tree.depth(leaf) {
            return Err(bad(format!(
                "{} accepted tokens on a path of depth {}",
                v.accepted,
                tree.depth(leaf)
            )));
        }
        let after = decided + v.accepted;
        let total = match &v.tail {
            Tail::Correction(t) => {
                if *t as usize >= self.vocab {
                    return Err(bad(format!("correction token {t} outside the vocabulary")));
                }
                after + 1
            }
            Tail::Complete => after,
            Tail::Filled(f) => {
                if let Some(&t) = f.iter().find(|&&t| t as usize >= self.vocab) {
                    return Err(bad(format!("filled token {t} outside the vocabulary")));
                }
                after + f.len()
            }
            Tail::Rewrite(a) => {
                if let Some(&t) = a.iter().find(|&&t| t as usize >= self.vocab) {
                    return Err(bad(format!("rewritten token {t} outside the vocabulary")));
                }
                a.len()
            }
        };
        match &v.tail {
            Tail::Correction(_) if total > horizon => {
                return Err(bad(format!("{total} tokens exceed the horizon {horizon}")))
            }
            Tail::Complete | Tail::Filled(_) | Tail::Rewrite(_) if total != horizon => {
                return Err(bad(format!(
                    "{:?} leaves the action at {total} of {horizon} tokens",
                    v.tail
                )))
            }
            _ => {}
        }
        if !with_target && total != horizon {
            return Err(bad(
                "a round without a target pass must complete the action".into(),
            ));
        }
        Ok(tree.ancestor_at_depth(leaf, v.accepted))
    }
}

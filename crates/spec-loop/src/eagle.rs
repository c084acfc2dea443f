//! EAGLE-2 dynamic draft trees.
//!
//! The builder follows `topK_genrate` in EAGLE-2 / Spec-VLA (`cnets.py`): expand the root into
//! its `top_k` most likely children; then, for `depth` rounds, expand each of the `top_k` frontier
//! nodes into `top_k` children, score every child by cumulative log-probability (parent score +
//! child log-prob) and keep the `top_k` best children as the next frontier. Every expanded child
//! stays in the candidate pool. Finally the best `total_tokens - 1` pool nodes by cumulative
//! score (ties: earlier-created first) become the tree, together with the root. The deepest
//! possible draft is therefore `depth + 1` levels. Defaults (50 / 4 / 8) are the paper's.
//!
//! Because log-probabilities are ≤ 0, a parent's score is never below its child's, and ties
//! favour the earlier-created parent, so the selection is ancestor-closed; the builder still
//! closes it explicitly so that a drafter reporting positive scores cannot corrupt the tree.

use crate::tree::{DraftTree, NodeId};
use crate::BoxError;

/// EAGLE-2 tree settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Eagle2Config {
    /// Tree size in nodes, root included (EAGLE-2 `total_tokens`; 49 draft nodes + root).
    pub total_tokens: usize,
    /// Expansion rounds after the first top-k: the deepest draft is `depth + 1` levels.
    pub depth: usize,
    /// Children per expanded node, and frontier width per level.
    pub top_k: usize,
}

impl Default for Eagle2Config {
    fn default() -> Self {
        Eagle2Config {
            total_tokens: 50,
            depth: 4,
            top_k: 8,
        }
    }
}

/// One proposed child: a token and its log-probability under the drafter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Token id.
    pub token: u32,
    /// Log-probability of the token given its parent's path (≤ 0 for a proper distribution).
    pub logp: f32,
}

/// What the builder needs from a drafter: the top-k children of some frontier nodes.
pub trait TreeExpander {
    /// For every node in `frontier` (ids into `pool`, whose root-to-node paths give the context),
    /// append exactly `k` candidates, best first, to `out` (so `out` grows by
    /// `frontier.len() * k`). One call is one drafter forward pass over the frontier.
    fn expand(
        &mut self,
        pool: &DraftTree,
        frontier: &[NodeId],
        k: usize,
        out: &mut Vec<Candidate>,
    ) -> Result<(), BoxError>;
}

/// Reusable buffers for [`Eagle2Config::build`], so that building allocates nothing in steady state.
#[derive(Debug, Default, Clone)]
pub struct Eagle2Scratch {
    pool: Option<DraftTree>,
    scores: Vec<f32>,
    frontier: Vec<NodeId>,
    next_frontier: Vec<NodeId>,
    cands: Vec<Candidate>,
    order: Vec<NodeId>,
    keep: Vec<bool>,
    map: Vec<usize>,
}

impl Eagle2Config {
    /// Levels the builder will expand when at most `max_depth` draft tokens can still be used.
    pub fn levels(&self, max_depth: usize) -> usize {
        (self.depth + 1).min(max_depth)
    }

    /// Builds the dynamic tree below `root` into `out`; returns the number of drafter passes.
    pub fn build(
        &self,
        root: u32,
        max_depth: usize,
        expander: &mut dyn TreeExpander,
        scratch: &mut Eagle2Scratch,
        out: &mut DraftTree,
    ) -> Result<usize, BoxError> {
        out.reset(root);
        let levels = self.levels(max_depth);
        if levels == 0 || self.top_k == 0 || self.total_tokens <= 1 {
            return Ok(0);
        }
        let k = self.top_k;
        let pool = scratch.pool.get_or_insert_with(|| DraftTree::new(root));
        pool.reset(root);
        scratch.scores.clear();
        scratch.scores.push(0.0);
        scratch.frontier.clear();
        scratch.frontier.push(0);
        let mut passes = 0;
        for level in 0..levels {
            scratch.cands.clear();
            expander.expand(pool, &scratch.frontier, k, &mut scratch.cands)?;
            passes += 1;
            let expected = scratch.frontier.len() * k;
            if scratch.cands.len() != expected {
                return Err(format!(
                    "drafter returned {} candidates for {} frontier nodes × top-{k} (expected {expected})",
                    scratch.cands.len(),
                    scratch.frontier.len()
                )
                .into());
            }
            let first_new = pool.len();
            for (fi, &parent) in scratch.frontier.iter().enumerate() {
                for c in &scratch.cands[fi * k..(fi + 1) * k] {
                    if !c.logp.is_finite() && c.logp != f32::NEG_INFINITY {
                        return Err(format!("drafter log-probability is {}", c.logp).into());
                    }
                    pool.push(parent, c.token)?;
                    scratch.scores.push(scratch.scores[parent] + c.logp);
                }
            }
            if level + 1 == levels {
                break;
            }
            // Next frontier: the top-k children of this level by cumulative score.
            scratch.next_frontier.clear();
            scratch.next_frontier.extend(first_new..pool.len());
            let scores = &scratch.scores;
            let by_score = |a: &NodeId, b: &NodeId| {
                scores[*b]
                    .partial_cmp(&scores[*a])
                    .unwrap_or(std::cmp::Ordering::Equal)
                    .then(a.cmp(b))
            };
            if scratch.next_frontier.len() > k {
                scratch
                    .next_frontier
                    .select_nth_unstable_by(k - 1, by_score);
                scratch.next_frontier.truncate(k);
            }
            scratch.next_frontier.sort_unstable();
            std::mem::swap(&mut scratch.frontier, &mut scratch.next_frontier);
        }

        // Global top (total_tokens - 1) by score, ties to the earlier node.
        let budget = self.total_tokens - 1;
        scratch.order.clear();
        scratch.order.extend(1..pool.len());
        let scores = &scratch.scores;
        let by_score = |a: &NodeId, b: &NodeId| {
            scores[*b]
                .partial_cmp(&scores[*a])
                .unwrap_or(std::cmp::Ordering::Equal)
                .then(a.cmp(b))
        };
        if scratch.order.len() > budget {
            scratch.order.select_nth_unstable_by(budget - 1, by_score);
            scratch.order.truncate(budget);
        }
        scratch.keep.clear();
        scratch.keep.resize(pool.len(), false);
        scratch.keep[0] = true;
        for &n in &scratch.order {
            // Close under ancestors (a no-op for proper log-probabilities).
            let mut cur = n;
            while !scratch.keep[cur] {
                scratch.keep[cur] = true;
                cur = pool.parent(cur).unwrap_or(0);
            }
        }
        // Pool ids are already depth-ordered, so emitting kept nodes in id order keeps depth order.
        scratch.map.clear();
        scratch.map.resize(pool.len(), usize::MAX);
        scratch.map[0] = 0;
        for n in 1..pool.len() {
            if scratch.keep[n] {
                let parent = scratch.map[pool.parent(n).unwrap_or(0)];
                scratch.map[n] = out.push(parent, pool.token(n))?;
            }
        }
        Ok(passes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Children of a node: tokens `10 * depth + r` with log-prob `-(r + 1) * scale`.
    struct Fixed;
    impl TreeExpander for Fixed {
        fn expand(
            &mut self,
            pool: &DraftTree,
            frontier: &[NodeId],
            k: usize,
            out: &mut Vec<Candidate>,
        ) -> Result<(), BoxError> {
            for &f in frontier {
                for r in 0..k {
                    out.push(Candidate {
                        token: (10 * (pool.depth(f) + 1) + r) as u32,
                        logp: -((r + 1) as f32) * 0.5,
                    });
                }
            }
            Ok(())
        }
    }

    #[test]
    fn default_tree_has_fifty_nodes_and_at_most_five_levels() {
        let cfg = Eagle2Config::default();
        let mut out = DraftTree::new(0);
        let passes = cfg
            .build(1, 6, &mut Fixed, &mut Eagle2Scratch::default(), &mut out)
            .unwrap();
        assert_eq!(passes, 5);
        assert_eq!(out.len(), 50);
        assert!(out.max_depth() <= 5);
    }

    #[test]
    fn tree_respects_remaining_depth() {
        let cfg = Eagle2Config::default();
        let mut out = DraftTree::new(0);
        let passes = cfg
            .build(1, 2, &mut Fixed, &mut Eagle2Scratch::default(), &mut out)
            .unwrap();
        assert_eq!(passes, 2);
        assert_eq!(out.max_depth(), 2);
        // 8 + 64 candidates, keep 49.
        assert_eq!(out.len(), 50);
    }

    #[test]
    fn small_pools_are_kept_whole_and_budgets_cut_the_worst_nodes() {
        let cfg = Eagle2Config {
            total_tokens: 50,
            depth: 1,
            top_k: 2,
        };
        let mut out = DraftTree::new(0);
        cfg.build(1, 7, &mut Fixed, &mut Eagle2Scratch::default(), &mut out)
            .unwrap();
        // 2 children of the root, 2 children of each of them.
        assert_eq!(out.len(), 7);
        let cfg = Eagle2Config {
            total_tokens: 4,
            ..cfg
        };
        cfg.build(1, 7, &mut Fixed, &mut Eagle2Scratch::default(), &mut out)
            .unwrap();
        // Scores: d1 = -0.5, -1.0; d2 under the best = -1.0, -1.5; keep the best three.
        assert_eq!(out.tokens(), &[1, 10, 11, 20]);
        assert_eq!(out.parent(3), Some(1));
    }
}

//! [`OnnxTarget`]'s prefill drafting: the prompt and a draft tree in one decoder pass, and the
//! commit that keeps the prompt and one root-to-node path of it (see
//! [`wasd_spec_loop::TargetModel::prefill_scoring`]).

use wasd_spec_loop::{DraftTree, NodeId, Observation, PatchEmbeddings};

use super::{OnnxTarget, MASKED};
use crate::AdapterError;

impl OnnxTarget {
    pub(super) fn prefill_scoring_impl(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
        tree: &DraftTree,
        target_next: &mut Vec<u32>,
    ) -> Result<(), AdapterError> {
        if self.reuse.is_some() {
            return Err(AdapterError::State(
                "prefill drafting does not combine with prefill reuse".into(),
            ));
        }
        self.check_patches(patches)?;
        let ids = self.prompt_ids(obs.instruction)?;
        self.assemble_prompt(&ids, patches)?;
        let l = self.rows_tokens.len();
        let drafted = self.embed_ids(&tree.tokens()[1..])?;
        let t = l + drafted.len() / self.hidden;
        self.fill_prompt_tree_bias(l, tree);
        self.positions.clear();
        self.positions.extend(0..l as i64);
        self.positions
            .extend(tree.depths().skip(1).map(|d| (l - 1 + d) as i64));
        let mut embeds = std::mem::take(&mut self.prefill_embeds);
        embeds.extend_from_slice(&drafted);
        self.cache.reset()?;
        self.scored = None;
        let r = self.run_decoder(&embeds, t, t - l + 1);
        embeds.truncate(l * self.hidden);
        self.prefill_embeds = embeds;
        r?;
        self.greedy_tokens(target_next)?;
        self.scored = Some(tree.clone());
        self.scored_prompt = l;
        self.scored_draft_embeds = drafted;
        Ok(())
    }

    /// The additive bias `[t, t]` of a pass over `l` prompt rows then the tree's nodes after its
    /// root: the prompt causal; a node sees the whole prompt, its ancestors and itself.
    fn fill_prompt_tree_bias(&mut self, l: usize, tree: &DraftTree) {
        let n = tree.len() - 1;
        let t = l + n;
        self.bias.clear();
        self.bias.resize(t * t, MASKED);
        for q in 0..l {
            self.bias[q * t..q * t + q + 1].fill(0.0);
        }
        for node in 1..=n {
            let row = &mut self.bias[(l + node - 1) * t..(l + node) * t];
            row[..l].fill(0.0);
            for a in 1..=node {
                if tree.is_ancestor_or_self(a, node) {
                    row[l + a - 1] = 0.0;
                }
            }
        }
    }

    /// After `prefill_scoring`: keeps the prompt rows and the nodes of `kept` (a validated
    /// root-to-node path; the root has no row) in the cache; the hidden rows, row tokens and
    /// input embeddings become those of the prompt followed by the kept nodes, as after a plain
    /// prefill of that longer prompt.
    pub(super) fn commit_prompt_and_path(
        &mut self,
        tree: &DraftTree,
        kept: &[NodeId],
    ) -> Result<(), AdapterError> {
        let l = std::mem::take(&mut self.scored_prompt);
        let rows: Vec<usize> = (0..l).chain(kept[1..].iter().map(|&n| l + n - 1)).collect();
        self.cache.commit_gather(&rows)?;
        let h = self.hidden;
        if !self.scored_hidden.is_empty() {
            let mut hidden = Vec::with_capacity(rows.len() * h);
            for &r in &rows {
                hidden.extend_from_slice(&self.scored_hidden[r * h..(r + 1) * h]);
            }
            self.rows_hidden = hidden;
        } else {
            self.rows_hidden.clear();
        }
        self.rows_tokens.truncate(l);
        for &n in &kept[1..] {
            self.rows_tokens.push(Some(tree.token(n)));
            self.prefill_embeds
                .extend_from_slice(&self.scored_draft_embeds[(n - 1) * h..n * h]);
        }
        Ok(())
    }
}

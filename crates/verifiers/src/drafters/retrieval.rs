//! HeiSD's retrieval drafter: top-K demonstration actions from a [`RetrievalStore`], drafted as
//! the sequence-level tree over the positions still missing (spec `docs/specs/verifiers.md`
//! §3(a)). See [`crate::heisd`] for how [`crate::HeiSd`] verifies its proposals.

use serde::{Deserialize, Serialize};
use wasd_spec_loop::{BoxError, DraftContext, DraftTree, Drafter, Proposal, ProposalSource};

use crate::heisd::{default_groups, group_of, TokenGroup};
use crate::retrieval::{cosine, Hit, RetrievalStore};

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

//! [`OnnxTarget`]'s cross-frame prefill reuse (see [`crate::reuse`]): the plan against the
//! episode's previous prefill, the pass over the rows that must be computed, and the memory the
//! next prefill plans against.

use wasd_spec_loop::{BoxError, EpisodeState, PatchEmbeddings};

use super::{OnnxTarget, MASKED};
use crate::reuse::{positional_bias, PrefillMemory, PrefillReuseConfig, ReuseCounts, ReusePlan};
use crate::AdapterError;

impl OnnxTarget {
    /// Turns cross-frame prefill reuse on (`Some`) or off (`None`, the default). With it on the
    /// target keeps its previous prefill as episode state, and its outputs are no longer exactly
    /// its own (never lossless). Changing it forgets the memory.
    pub fn set_prefill_reuse(
        &mut self,
        cfg: Option<PrefillReuseConfig>,
    ) -> Result<(), AdapterError> {
        if let Some(c) = &cfg {
            c.validate().map_err(AdapterError::Incompatible)?;
        }
        self.reuse = cfg;
        self.forget_prefills();
        Ok(())
    }

    /// What the latest prefill reused and computed.
    pub fn last_prefill_reuse(&self) -> ReuseCounts {
        self.last_reuse
    }

    /// Drops the episode's prefill memory (the next prefill computes every row).
    pub(super) fn forget_prefills(&mut self) {
        self.memory = None;
        self.last_reuse = ReuseCounts::default();
    }

    /// Which rows the coming prefill can reuse, when reuse is on and the memory fits.
    pub(super) fn reuse_plan(
        &self,
        ids: &[u32],
        image_start: usize,
        patches: &[f32],
    ) -> Option<ReusePlan> {
        let (cfg, memory) = (self.reuse.as_ref()?, self.memory.as_ref()?);
        memory.plan(cfg, ids, self.rows_tokens.len(), image_start, patches)
    }

    /// The prefill of `plan`: the reused rows' keys and values loaded from the memory as the
    /// cache, the computed rows through the decoder at their own positions, attending to every
    /// row at a position not after theirs. The cache ends with every prompt row (reused ones
    /// first); `rows_hidden` holds every prompt row's hidden state in position order.
    pub(super) fn run_reusing_prefill(&mut self, plan: &ReusePlan) -> Result<(), AdapterError> {
        let memory = self
            .memory
            .as_ref()
            .ok_or_else(|| AdapterError::State("a reuse plan without a memory".into()))?;
        let h = self.hidden;
        self.cache.load_rows(&memory.kv, memory.len, &plan.reused)?;
        self.rows_hidden.clear();
        self.rows_hidden.extend_from_slice(&memory.hidden);
        let mut embeds = Vec::with_capacity(plan.computed.len() * h);
        for &pos in &plan.computed {
            embeds.extend_from_slice(&self.prefill_embeds[pos * h..(pos + 1) * h]);
        }
        positional_bias(&plan.reused, &plan.computed, MASKED, &mut self.bias);
        self.positions.clear();
        self.positions
            .extend(plan.computed.iter().map(|&p| p as i64));
        self.run_decoder(&embeds, plan.computed.len(), 1)?;
        self.cache.commit_all()?;
        if self.scored_hidden.len() == plan.computed.len() * h
            && self.rows_hidden.len() == self.rows_tokens.len() * h
        {
            for (j, &pos) in plan.computed.iter().enumerate() {
                self.rows_hidden[pos * h..(pos + 1) * h]
                    .copy_from_slice(&self.scored_hidden[j * h..(j + 1) * h]);
            }
        } else {
            self.rows_hidden.clear();
        }
        Ok(())
    }

    /// Records the prefill just run as the memory the next one plans against (reuse on only).
    pub(super) fn remember_prefill(
        &mut self,
        ids: Vec<u32>,
        image_start: usize,
        patches: &PatchEmbeddings,
        plan: Option<ReusePlan>,
    ) -> Result<(), AdapterError> {
        if self.reuse.is_none() {
            return Ok(());
        }
        let len = self.rows_tokens.len();
        match (plan, self.memory.as_mut()) {
            (Some(plan), Some(memory)) => {
                let first = plan.reused.len();
                self.cache
                    .scatter_rows(first, &mut memory.kv, len, &plan.computed)?;
                memory.hidden.clone_from(&self.rows_hidden);
                memory.update_patches(&plan, &patches.data);
                self.last_reuse = ReuseCounts {
                    reused: plan.reused.len(),
                    computed: plan.computed.len(),
                };
            }
            _ => {
                self.memory = Some(PrefillMemory {
                    ids,
                    len,
                    image_start,
                    patches: self.grid.0 * self.grid.1,
                    kv: self.cache.snapshot()?,
                    hidden: self.rows_hidden.clone(),
                    anchor: patches.data.clone(),
                    age: vec![0; self.grid.0 * self.grid.1],
                });
                self.last_reuse = ReuseCounts {
                    reused: 0,
                    computed: len,
                };
            }
        }
        Ok(())
    }

    /// Moves the episode's prefill memory out (the episode state of a target with reuse on).
    pub(super) fn take_memory(&mut self) -> Option<EpisodeState> {
        self.reuse?;
        let memory = self.memory.take();
        self.last_reuse = ReuseCounts::default();
        Some(EpisodeState::new(memory))
    }

    /// Puts back a memory [`OnnxTarget::take_memory`] moved out.
    pub(super) fn restore_memory(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        if self.reuse.is_none() {
            return Err("this target keeps no episode state (prefill reuse is off)".into());
        }
        self.memory = state.downcast::<Option<PrefillMemory>>("the ONNX target")?;
        Ok(())
    }
}

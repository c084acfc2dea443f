//! [`OnnxTarget`]'s prefill: the prompt's ids and layout, then either the whole prompt through
//! the decoder or, with prefill reuse on, only the rows the previous frame's cannot stand in for
//! (see [`super::reuse`]).

use std::time::Instant;

use wasd_spec_loop::{Observation, PatchEmbeddings};

use super::{OnnxTarget, MASKED};
use crate::AdapterError;

impl OnnxTarget {
    pub(super) fn prefill_impl(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
    ) -> Result<u32, AdapterError> {
        self.check_patches(patches)?;
        let ids = self.prompt_ids(obs.instruction)?;
        let image_start = self.assemble_prompt(&ids, patches)?;
        let plan = self.reuse_plan(&ids, image_start, &patches.data);
        let run = match &plan {
            Some(plan) => self.run_reusing_prefill(plan),
            None => self.run_full_prefill(),
        };
        if let Err(e) = run.and_then(|()| self.remember_prefill(ids, image_start, patches, plan)) {
            self.forget_prefills();
            return Err(e);
        }
        self.scored = None;
        let mut first = Vec::with_capacity(1);
        self.greedy_tokens(&mut first)?;
        Ok(first[0])
    }

    /// The patch embeddings fit the decoder's grid and width.
    pub(super) fn check_patches(&self, patches: &PatchEmbeddings) -> Result<(), AdapterError> {
        let (h, n_v) = (self.hidden, self.grid.0 * self.grid.1);
        if patches.data.len() != n_v * h {
            return Err(AdapterError::Incompatible(format!(
                "patch embeddings have {} values, the decoder expects {n_v} patches x {h}",
                patches.data.len()
            )));
        }
        Ok(())
    }

    /// The prompt's token ids. The instruction rarely changes within an episode: it is
    /// tokenized once. Its length is checked against the positions before tokenizing (bytes)
    /// and before anything sized by it is allocated (ids): a too-long prompt is the caller's
    /// error.
    pub(super) fn prompt_ids(&mut self, instruction: &str) -> Result<Vec<u32>, AdapterError> {
        if let Some((instr, ids)) = &self.prompt_cache {
            if instr == instruction {
                return Ok(ids.clone());
            }
        }
        self.budget.check_bytes(instruction, 0)?;
        let tp = Instant::now();
        let ids = self.prompter.prompt_ids(instruction)?;
        self.times.preprocess += tp.elapsed();
        self.budget.check_ids(ids.len(), 0)?;
        self.prompt_cache = Some((instruction.to_string(), ids.clone()));
        Ok(ids)
    }

    /// Lays the prompt out in the manifest's order into `prefill_embeds` / `rows_tokens`;
    /// returns the position of the first image row.
    pub(super) fn assemble_prompt(
        &mut self,
        ids: &[u32],
        patches: &PatchEmbeddings,
    ) -> Result<usize, AdapterError> {
        let (h, n_v) = (self.hidden, self.grid.0 * self.grid.1);
        let text = self.embed_ids(ids)?;
        self.prefill_embeds.clear();
        self.rows_tokens.clear();
        let mut image_start = 0;
        for seg in self.prompter.spec().layout.clone() {
            match seg.as_str() {
                "bos" => {
                    self.prefill_embeds.extend_from_slice(&text[..h]);
                    self.rows_tokens.push(Some(ids[0]));
                }
                "image" => {
                    image_start = self.rows_tokens.len();
                    self.prefill_embeds.extend_from_slice(&patches.data);
                    self.rows_tokens.extend(std::iter::repeat_n(None, n_v));
                }
                "text" => {
                    self.prefill_embeds.extend_from_slice(&text[h..]);
                    self.rows_tokens.extend(ids[1..].iter().map(|&t| Some(t)));
                }
                other => {
                    return Err(self
                        .manifest
                        .error(format!("unknown prompt layout segment `{other}`"))
                        .into())
                }
            }
        }
        Ok(image_start)
    }

    /// The whole prompt through the decoder, causally, into a fresh cache.
    fn run_full_prefill(&mut self) -> Result<(), AdapterError> {
        let l = self.rows_tokens.len();
        self.cache.reset()?;
        self.bias.clear();
        self.bias.resize(l * l, 0.0);
        for q in 0..l {
            for k in q + 1..l {
                self.bias[q * l + k] = MASKED;
            }
        }
        self.positions.clear();
        self.positions.extend(0..l as i64);
        let embeds = std::mem::take(&mut self.prefill_embeds);
        let r = self.run_decoder(&embeds, l, 1);
        self.prefill_embeds = embeds;
        r?;
        self.cache.commit_all()?;
        self.rows_hidden.clear();
        self.rows_hidden.extend_from_slice(&self.scored_hidden);
        Ok(())
    }
}

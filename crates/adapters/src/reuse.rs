//! Cross-frame prefill reuse (opt-in, lossy), in the spirit of VLA-Cache (Xu et al., 2025,
//! arXiv:2502.02175): consecutive control steps of an episode see nearly the same image, so the
//! key/value rows of image patches whose embedding barely changed are taken from the previous
//! prefill instead of being computed again. Only the changed patches, the text and the prompt's
//! last row go through the decoder; they attend to the reused rows at their own positions.
//!
//! What it changes: a reused row's keys and values were computed while attending to the
//! previous frame's other patches, so the target's outputs are no longer exactly its own
//! (a policy with reuse is never lossless). A patch is reused only when the cosine similarity of
//! its (world-biased) embedding to the embedding its cached row was computed from is at least
//! [`PrefillReuseConfig::threshold`], and for at most [`PrefillReuseConfig::max_age`] steps in a
//! row, so drift cannot accumulate unboundedly. Token rows before the first patch (BOS) depend
//! only on themselves and are reused exactly; every other token row is recomputed.
//!
//! The memory is episode state: it lives in the target between the actions of an episode and
//! moves with the [`wasd_spec_loop::Episode`] (sessions never share it).

use serde::{Deserialize, Serialize};

/// `[target.prefill_reuse]`: when a patch's cached key/value rows may stand in for new ones.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrefillReuseConfig {
    /// Minimum cosine similarity between a patch's embedding now and the one its cached rows
    /// were computed from (in `(0, 1]`; 1 reuses only identical patches).
    pub threshold: f32,
    /// Steps in a row a patch's rows may be reused before they are computed again (>= 1; the
    /// default 1 alternates reuse and recomputation: on the bundled LIBERO-Object target, 2 and
    /// more collapsed closed-loop success on the validation split, docs/results/prefill-reuse.md).
    #[serde(default = "default_max_age")]
    pub max_age: u32,
}

fn default_max_age() -> u32 {
    1
}

impl PrefillReuseConfig {
    /// Checks the knobs' ranges; the message names the bad one.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.threshold > 0.0 && self.threshold <= 1.0) {
            return Err(format!(
                "target.prefill_reuse.threshold must be in (0, 1], got {}",
                self.threshold
            ));
        }
        if self.max_age == 0 {
            return Err("target.prefill_reuse.max_age must be >= 1".into());
        }
        Ok(())
    }
}

/// What one prefill did with the memory.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReuseCounts {
    /// Prompt rows whose key/value rows came from the previous prefill.
    pub reused: usize,
    /// Prompt rows the decoder computed.
    pub computed: usize,
}

/// The previous prefill of an episode, by prompt position: what the next one may reuse.
#[derive(Debug, Clone, Default)]
pub(crate) struct PrefillMemory {
    /// Prompt token ids the rows were computed for (the instruction must not change).
    pub ids: Vec<u32>,
    /// Prompt length in rows.
    pub len: usize,
    /// First image row and patch count.
    pub image_start: usize,
    pub patches: usize,
    /// Per KV tensor (`past_key_values` input order), `[kv_heads, len, head_dim]`, by position.
    pub kv: Vec<Vec<f32>>,
    /// Last-layer hidden state per position, `[len, hidden]` (empty when the target has none).
    pub hidden: Vec<f32>,
    /// Per patch, the embedding its cached rows were computed from, `[patches, width]`.
    pub anchor: Vec<f32>,
    /// Per patch, consecutive prefills its rows have been reused in.
    pub age: Vec<u32>,
}

/// Which rows a prefill reuses and which it computes, both in position order.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(crate) struct ReusePlan {
    pub reused: Vec<usize>,
    pub computed: Vec<usize>,
}

/// Cosine similarity of two equal-length vectors (1 for two zero vectors, 0 for one).
fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut ab, mut aa, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    for (&x, &y) in a.iter().zip(b) {
        ab += f64::from(x) * f64::from(y);
        aa += f64::from(x) * f64::from(x);
        bb += f64::from(y) * f64::from(y);
    }
    if aa == 0.0 && bb == 0.0 {
        return 1.0;
    }
    if aa == 0.0 || bb == 0.0 {
        return 0.0;
    }
    (ab / (aa.sqrt() * bb.sqrt())) as f32
}

impl PrefillMemory {
    /// The plan for a prefill of `len` rows with prompt `ids` and patch embeddings `patches`
    /// (`[n, width]`, image rows at `image_start..image_start + n`), or `None` when nothing can
    /// be reused (another instruction or layout, or no patch similar enough).
    pub fn plan(
        &self,
        cfg: &PrefillReuseConfig,
        ids: &[u32],
        len: usize,
        image_start: usize,
        patches: &[f32],
    ) -> Option<ReusePlan> {
        let n = self.patches;
        if ids != self.ids.as_slice()
            || len != self.len
            || image_start != self.image_start
            || n == 0
            || patches.len() != self.anchor.len()
        {
            return None;
        }
        let width = patches.len() / n;
        let mut plan = ReusePlan::default();
        for pos in 0..len {
            let keep = if pos + 1 == len {
                false // the prompt's last row gives the first token: always computed
            } else if pos < image_start {
                true // token rows before the image attend only to each other: exact
            } else if pos < image_start + n {
                let i = pos - image_start;
                let rows = i * width..(i + 1) * width;
                self.age[i] < cfg.max_age
                    && cosine(&patches[rows.clone()], &self.anchor[rows]) >= cfg.threshold
            } else {
                false // text after the image attends to the changed patches
            };
            if keep {
                plan.reused.push(pos);
            } else {
                plan.computed.push(pos);
            }
        }
        let reused_patches = plan
            .reused
            .iter()
            .filter(|&&p| p >= image_start && p < image_start + n)
            .count();
        (reused_patches > 0).then_some(plan)
    }

    /// After a reuse pass: the computed rows' patches are new anchors, the reused ones age.
    pub fn update_patches(&mut self, plan: &ReusePlan, patches: &[f32]) {
        let n = self.patches;
        let width = patches.len() / n.max(1);
        for &pos in &plan.reused {
            if let Some(i) = pos.checked_sub(self.image_start).filter(|&i| i < n) {
                self.age[i] += 1;
            }
        }
        for &pos in &plan.computed {
            if let Some(i) = pos.checked_sub(self.image_start).filter(|&i| i < n) {
                self.age[i] = 0;
                self.anchor[i * width..(i + 1) * width]
                    .copy_from_slice(&patches[i * width..(i + 1) * width]);
            }
        }
    }
}

/// The additive attention bias `[t, p + t]` of a pass whose cached rows sit at positions
/// `cached` and whose new rows sit at `new` (each row attends to every row at a position not
/// after its own), written into `out`.
pub(crate) fn positional_bias(cached: &[usize], new: &[usize], masked: f32, out: &mut Vec<f32>) {
    let (p, t) = (cached.len(), new.len());
    out.clear();
    out.reserve(t * (p + t));
    for &q in new {
        out.extend(cached.iter().map(|&k| if k <= q { 0.0 } else { masked }));
        out.extend(new.iter().map(|&k| if k <= q { 0.0 } else { masked }));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn memory(patches: Vec<f32>, n: usize) -> PrefillMemory {
        PrefillMemory {
            ids: vec![1, 5, 6],
            len: 1 + n + 2,
            image_start: 1,
            patches: n,
            kv: Vec::new(),
            hidden: Vec::new(),
            anchor: patches,
            age: vec![0; n],
        }
    }

    const CFG: PrefillReuseConfig = PrefillReuseConfig {
        threshold: 0.99,
        max_age: 2,
    };

    #[test]
    fn only_similar_patches_and_the_bos_row_are_reused() {
        // 3 patches of width 2; the second one turns by 90 degrees.
        let m = memory(vec![1.0, 0.0, 1.0, 0.0, 0.5, 0.5], 3);
        let now = [1.0, 0.0, 0.0, 1.0, 0.5, 0.5];
        let plan = m.plan(&CFG, &[1, 5, 6], 6, 1, &now).unwrap();
        assert_eq!(plan.reused, vec![0, 1, 3]);
        assert_eq!(plan.computed, vec![2, 4, 5]);
    }

    #[test]
    fn another_instruction_or_no_similar_patch_reuses_nothing() {
        let m = memory(vec![1.0, 0.0, 0.0, 1.0], 2);
        assert!(m
            .plan(&CFG, &[1, 5, 7], 5, 1, &[1.0, 0.0, 0.0, 1.0])
            .is_none());
        assert!(m
            .plan(&CFG, &[1, 5, 6], 5, 1, &[0.0, 1.0, 1.0, 0.0])
            .is_none());
        assert!(m
            .plan(&CFG, &[1, 5, 6], 5, 1, &[1.0, 0.0, 0.0, 1.0])
            .is_some());
    }

    #[test]
    fn rows_age_out_after_max_age_reuses() {
        let mut m = memory(vec![1.0, 0.0], 1);
        let now = [1.0, 0.0];
        for _ in 0..CFG.max_age {
            let plan = m.plan(&CFG, &[1, 5, 6], 4, 1, &now).unwrap();
            m.update_patches(&plan, &now);
        }
        assert!(m.plan(&CFG, &[1, 5, 6], 4, 1, &now).is_none());
    }

    #[test]
    fn recomputed_patches_become_the_new_anchor() {
        let mut m = memory(vec![1.0, 0.0, 1.0, 0.0], 2);
        let now = [1.0, 0.0, 0.0, 1.0];
        let plan = m.plan(&CFG, &[1, 5, 6], 5, 1, &now).unwrap();
        m.update_patches(&plan, &now);
        assert_eq!(m.anchor, now.to_vec());
        assert_eq!(m.age, vec![1, 0]);
    }

    #[test]
    fn the_bias_lets_each_row_see_every_position_up_to_its_own() {
        let mut b = Vec::new();
        positional_bias(&[0, 2], &[1, 3], -1.0, &mut b);
        // row at 1: sees 0, not 2; sees itself, not 3. Row at 3: sees everything.
        assert_eq!(b, vec![0.0, -1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn knobs_out_of_range_are_refused() {
        for (threshold, max_age) in [(0.0, 1), (1.5, 1), (f32::NAN, 1), (0.9, 0)] {
            assert!(PrefillReuseConfig { threshold, max_age }
                .validate()
                .is_err());
        }
        assert!(CFG.validate().is_ok());
    }
}

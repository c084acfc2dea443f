//! `OnnxTarget`: an OpenVLA-style target through ONNX Runtime.
//!
//! vision encoder → (+ world bias, added by the loop) → token embeddings → prompt assembly in the
//! manifest's layout (OpenVLA: BOS, image patches, text, with the trailing `append_token_id`
//! rule) → decoder prefill with a KV cache. `score` runs every node of a draft tree in one pass
//! (additive attention bias from the ancestor mask, positions `P + depth`); `commit` keeps only
//! the accepted path (a move when everything scored is kept, a gather otherwise).

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ort::value::TensorRef;
use wasd_onnx::manifest::{DecoderSpec, ImageSpec, Manifest, ProprioSpec, PROPRIO_INPUT};
use wasd_onnx::{Model, RuntimeOptions};
use wasd_spec_loop::{
    argmax_rows, BoxError, DraftTree, EpisodeState, HiddenRows, NodeId, Observation,
    PatchEmbeddings, TargetInfo, TargetModel,
};

use crate::batch::Batcher;
use crate::embed::Embedder;
use crate::kv::KvCache;
use crate::limits::PromptBudget;
use crate::prompt::Prompter;
use crate::reuse::{PrefillMemory, PrefillReuseConfig, ReuseCounts};
use crate::AdapterError;
use wasd_onnx::image::{preprocess, ImageRef};

mod batched;
mod prefill;
mod prefill_draft;
mod reuse;
pub(crate) use batched::Sessions;

/// The additive bias value for masked attention entries (`torch.finfo(float32).min`).
pub const MASKED: f32 = f32::MIN;

/// Time spent inside `Session::run` versus around it (marshalling, cache handling).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RunTimes {
    /// Inside `Session::run` of the decoder.
    pub decoder_run: Duration,
    /// Inside `Session::run` of the embedding model.
    pub embed_run: Duration,
    /// Inside `Session::run` of the vision encoder.
    pub vision_run: Duration,
    /// Whole `prefill` / `score` / `commit` / `encode_image` calls.
    pub total: Duration,
    /// Decoder passes.
    pub decoder_passes: u64,
    /// Image preprocessing (resize, normalize) and prompt tokenization, not marshalling.
    pub preprocess: Duration,
}

/// The shared pieces of a target directory, loaded once: manifest, tokenizer, sessions.
pub struct OnnxTarget {
    manifest: Manifest,
    image: ImageSpec,
    proprio: Option<ProprioSpec>,
    decoder_spec: DecoderSpec,
    grid: (usize, usize),
    hidden: usize,
    prompter: Prompter,
    budget: PromptBudget,
    vision: Model,
    embed: Embedder,
    decoder: Model,
    cache: KvCache,
    // Per-query state.
    pixels: Vec<f32>,
    prefill_embeds: Vec<f32>,
    rows_hidden: Vec<f32>,
    rows_tokens: Vec<Option<u32>>,
    scored: Option<DraftTree>,
    /// Prompt rows before the scored tree's nodes: 0 after `score`, the prompt's length after
    /// `prefill_scoring` (whose root stands for the prompt's end and has no row).
    scored_prompt: usize,
    /// Embeddings of the tree nodes `prefill_scoring` fed after the prompt.
    scored_draft_embeds: Vec<f32>,
    scored_hidden: Vec<f32>,
    logits: Vec<f32>,
    bias: Vec<f32>,
    positions: Vec<i64>,
    times: RunTimes,
    prompt_cache: Option<(String, Vec<u32>)>,
    // Cross-frame prefill reuse (`set_prefill_reuse`): the knobs, the episode's previous
    // prefill, and what the latest prefill reused.
    reuse: Option<PrefillReuseConfig>,
    memory: Option<PrefillMemory>,
    last_reuse: ReuseCounts,
    // Cross-request batching (`set_batcher`): the shared rendezvous, and which models take part.
    batcher: Option<Arc<Batcher>>,
    batch_vision: bool,
    batch_decoder: bool,
    opts: RuntimeOptions,
}

impl std::fmt::Debug for OnnxTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxTarget")
            .field("name", &self.manifest.name)
            .field("dir", &self.manifest.dir)
            .finish()
    }
}

impl OnnxTarget {
    /// Loads and validates a target model directory.
    pub fn load(dir: &Path, opts: &RuntimeOptions) -> Result<Self, AdapterError> {
        let manifest = Manifest::load(dir)?;
        if manifest.kind != "target" {
            return Err(manifest
                .error(format!("kind is `{}`, expected `target`", manifest.kind))
                .into());
        }
        let image = manifest.section(&manifest.image, "image")?.clone();
        let decoder_spec = manifest.section(&manifest.decoder, "decoder")?.clone();
        let grid = *manifest.section(&manifest.patch_grid, "patch_grid")?;
        let prompt = manifest.section(&manifest.prompt, "prompt")?.clone();
        if decoder_spec.attention != "bias" {
            return Err(manifest
                .error(format!(
                    "decoder.attention `{}` is not supported; export the decoder with an additive \
                     `attention_bias` input",
                    decoder_spec.attention
                ))
                .into());
        }
        let prompter = Prompter::load(&manifest.require_file("tokenizer")?, prompt)?;
        let budget = PromptBudget::new(&manifest, &prompter)?;
        let load = |role: &str| -> Result<Model, AdapterError> {
            Ok(Model::load(
                &manifest.require_file(role)?,
                role,
                manifest.tensors_of(role),
                opts,
            )?)
        };
        let vision = load("vision_encoder")?;
        check_proprio_input(&manifest, &vision)?;
        let proprio = manifest.proprio.clone();
        let embed = Embedder::load(
            &manifest.require_file("embed_tokens")?,
            manifest.tensors_of("embed_tokens"),
            decoder_spec.vocab_size,
            manifest.hidden_size,
            opts,
        )?;
        let decoder = load("decoder")?;
        let cache = KvCache::new(
            decoder_spec.num_layers,
            decoder_spec.num_kv_heads,
            decoder_spec.head_dim,
        )?;
        let required: Vec<String> = ["inputs_embeds", "attention_bias", "position_ids"]
            .iter()
            .map(|s| s.to_string())
            .chain(cache.input_names.iter().cloned())
            .collect();
        for name in &required {
            if !decoder.has_input(name) {
                return Err(wasd_onnx::OnnxError::MissingTensor {
                    file: decoder.path.clone(),
                    direction: "input",
                    tensor: name.clone(),
                    available: decoder
                        .session
                        .inputs()
                        .iter()
                        .map(|o| o.name().to_string())
                        .collect::<Vec<_>>()
                        .join(", "),
                }
                .into());
            }
        }
        let hidden = manifest.hidden_size;
        Ok(OnnxTarget {
            manifest,
            image,
            proprio,
            decoder_spec,
            grid: (grid[0], grid[1]),
            hidden,
            prompter,
            budget,
            vision,
            embed,
            decoder,
            cache,
            pixels: Vec::new(),
            prefill_embeds: Vec::new(),
            rows_hidden: Vec::new(),
            rows_tokens: Vec::new(),
            scored: None,
            scored_prompt: 0,
            scored_draft_embeds: Vec::new(),
            scored_hidden: Vec::new(),
            logits: Vec::new(),
            bias: Vec::new(),
            positions: Vec::new(),
            times: RunTimes::default(),
            prompt_cache: None,
            reuse: None,
            memory: None,
            last_reuse: ReuseCounts::default(),
            batcher: None,
            batch_vision: false,
            batch_decoder: false,
            opts: *opts,
        })
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The robot-state input the vision encoder takes (`manifest.proprio`), if any: every
    /// observation must then carry exactly `dim` finite values in `Observation::proprio`.
    pub fn proprio(&self) -> Option<&ProprioSpec> {
        self.proprio.as_ref()
    }

    /// How prompts use the decoder's positions.
    pub fn prompt_budget(&self) -> &PromptBudget {
        &self.budget
    }

    /// The prompter (tokenizer + template).
    pub fn prompter(&self) -> &Prompter {
        &self.prompter
    }

    /// Run-time accounting since load (or the last [`OnnxTarget::reset_times`]).
    pub fn run_times(&self) -> RunTimes {
        RunTimes {
            embed_run: self.embed.run_time(),
            ..self.times
        }
    }

    /// Clears the run-time accounting.
    pub fn reset_times(&mut self) {
        self.times = RunTimes::default();
    }

    /// KV cache gathers (host copies) and zero-copy moves so far.
    pub fn cache_ops(&self) -> (u64, u64) {
        (self.cache.gathers(), self.cache.moves())
    }

    /// Positions in the cache.
    pub fn cached_len(&self) -> usize {
        self.cache.len()
    }

    /// Token embeddings `[ids.len(), H]`.
    pub fn embed_ids(&mut self, ids: &[u32]) -> Result<Vec<f32>, AdapterError> {
        let mut out = Vec::with_capacity(ids.len() * self.hidden);
        self.embed.embed(ids, &mut out)?;
        Ok(out)
    }

    /// Runs the decoder on `t` new positions; returns (logits `[t, V]`, hidden `[t, H]`) and
    /// leaves the presents pending in the cache.
    /// `last_rows`: copy only the logits of the last `last_rows` positions (prefill needs one).
    fn run_decoder(
        &mut self,
        embeds: &[f32],
        t: usize,
        last_rows: usize,
    ) -> Result<(), AdapterError> {
        let p = self.cache.len();
        let h = self.hidden;
        let v = self.decoder_spec.vocab_size;
        if let Some(max) = self.decoder_spec.max_positions {
            let deepest = self.positions.iter().copied().max().unwrap_or(0) as usize;
            if deepest >= max {
                return Err(AdapterError::TooLong {
                    len: deepest + 1,
                    max,
                });
            }
        }
        if let Some(b) = self.batcher.clone().filter(|_| self.batch_decoder) {
            return self.decoder_batched(&b, embeds, t, last_rows);
        }
        let err = |m: &Model, e: ort::Error| AdapterError::Onnx(m.run_error(e));
        let embeds_t = TensorRef::from_array_view(([1usize, t, h], embeds))
            .map_err(|e| err(&self.decoder, e))?;
        let bias_t = TensorRef::from_array_view(([1usize, 1, t, p + t], self.bias.as_slice()))
            .map_err(|e| err(&self.decoder, e))?;
        let pos_t = TensorRef::from_array_view(([1usize, t], self.positions.as_slice()))
            .map_err(|e| err(&self.decoder, e))?;
        let mut inputs: Vec<(
            std::borrow::Cow<'_, str>,
            ort::session::SessionInputValue<'_>,
        )> = Vec::with_capacity(3 + self.cache.values().len());
        inputs.push(("inputs_embeds".into(), embeds_t.into()));
        inputs.push(("attention_bias".into(), bias_t.into()));
        inputs.push(("position_ids".into(), pos_t.into()));
        for (name, value) in self.cache.input_names.iter().zip(self.cache.values()) {
            inputs.push((name.as_str().into(), value.into()));
        }
        let t0 = Instant::now();
        let file = self.decoder.path.clone();
        let mut outputs = self.decoder.run(inputs)?;
        self.times.decoder_run += t0.elapsed();
        self.times.decoder_passes += 1;
        {
            let (shape, logits) = outputs["logits"]
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("logits: {e}")))?;
            if logits.len() != t * v {
                return Err(wasd_onnx::OnnxError::OutputShape {
                    file,
                    tensor: "logits".into(),
                    expected: format!("[1, {t}, {v}]"),
                    found: shape.to_vec(),
                }
                .into());
            }
            self.logits.clear();
            self.logits
                .extend_from_slice(&logits[(t - last_rows.min(t)) * v..]);
        }
        self.scored_hidden.clear();
        if self.decoder_spec.hidden_states {
            if let Some(hv) = outputs.get("hidden_states") {
                let (_, hs) = hv
                    .try_extract_tensor::<f32>()
                    .map_err(|e| AdapterError::State(format!("hidden_states: {e}")))?;
                if hs.len() == t * h {
                    self.scored_hidden.extend_from_slice(hs);
                }
            }
        }
        self.cache.take_pending(&mut outputs, t)?;
        Ok(())
    }

    fn score_impl(
        &mut self,
        tree: &DraftTree,
        target_next: &mut Vec<u32>,
    ) -> Result<(), AdapterError> {
        if self.cache.is_empty() {
            return Err(AdapterError::State("score called before prefill".into()));
        }
        let p = self.cache.len();
        let t = tree.len();
        let embeds = self.embed_ids(tree.tokens())?;
        tree.ancestor_mask()
            .fill_additive_bias(p, MASKED, &mut self.bias);
        self.positions.clear();
        self.positions.extend(tree.positions(p).map(|x| x as i64));
        self.run_decoder(&embeds, t, t)?;
        self.greedy_tokens(target_next)?;
        self.scored = Some(tree.clone());
        self.scored_prompt = 0;
        Ok(())
    }

    /// The greedy token of every row of the latest pass's logits, into `out`.
    fn greedy_tokens(&self, out: &mut Vec<u32>) -> Result<(), AdapterError> {
        argmax_rows(&self.logits, self.decoder_spec.vocab_size, out).map_err(|source| {
            AdapterError::Logits {
                file: self.decoder.path.clone(),
                source,
            }
        })
    }

    fn commit_impl(&mut self, kept: &[NodeId]) -> Result<(), AdapterError> {
        let tree = self
            .scored
            .take()
            .ok_or_else(|| AdapterError::State("commit without a scored tree".into()))?;
        if kept.first() != Some(&0) {
            return Err(AdapterError::State(
                "a commit must start at the root".into(),
            ));
        }
        for w in kept.windows(2) {
            if tree.parent(w[1]) != Some(w[0]) {
                return Err(AdapterError::State(format!(
                    "commit path {kept:?} is not a root-to-node path of the scored tree"
                )));
            }
        }
        if self.scored_prompt > 0 {
            return self.commit_prompt_and_path(&tree, kept);
        }
        self.cache.commit_gather(kept)?;
        let h = self.hidden;
        self.rows_hidden.clear();
        self.rows_tokens.clear();
        if !self.scored_hidden.is_empty() {
            for &n in kept {
                self.rows_hidden
                    .extend_from_slice(&self.scored_hidden[n * h..(n + 1) * h]);
            }
        }
        self.rows_tokens
            .extend(kept.iter().map(|&n| Some(tree.token(n))));
        self.prefill_embeds.clear();
        Ok(())
    }

    fn timed<R>(
        &mut self,
        f: impl FnOnce(&mut Self) -> Result<R, AdapterError>,
    ) -> Result<R, BoxError> {
        let t0 = Instant::now();
        let r = f(self);
        self.times.total += t0.elapsed();
        r.map_err(|e| Box::new(e) as BoxError)
    }
}

/// The vision encoder's `proprio` input against `manifest.proprio` (contract 6.1): declared and
/// present, float32 `[batch, dim]` (the last dimension, when fixed, equal to `proprio.dim`), or
/// neither.
fn check_proprio_input(manifest: &Manifest, vision: &Model) -> Result<(), wasd_onnx::OnnxError> {
    use wasd_onnx::OnnxError;
    let file = vision.path.clone();
    match (&manifest.proprio, vision.input_shape(PROPRIO_INPUT)) {
        (None, None) => Ok(()),
        (Some(_), None) if vision.has_input(PROPRIO_INPUT) => Err(OnnxError::TensorMismatch {
            file,
            direction: "input",
            tensor: PROPRIO_INPUT.into(),
            expected: "a float32 tensor".into(),
            found: vision
                .describe_input(PROPRIO_INPUT)
                .unwrap_or_else(|| "?".into()),
        }),
        (Some(_), None) => Err(OnnxError::MissingTensor {
            file,
            direction: "input",
            tensor: PROPRIO_INPUT.into(),
            available: vision.input_names(),
        }),
        (None, Some(_)) => Err(OnnxError::UndeclaredTensor {
            file,
            direction: "input",
            tensor: PROPRIO_INPUT.into(),
            found: vision
                .describe_input(PROPRIO_INPUT)
                .unwrap_or_else(|| "?".into()),
            reason: format!(
                "{} declares no `proprio` (a target whose vision encoder takes robot state \
                 needs `\"proprio\": {{\"dim\": N, \"name\": ...}}`)",
                manifest.dir.join("manifest.json").display()
            ),
        }),
        (Some(p), Some((dtype, shape))) => {
            let fits = dtype == "float32"
                && shape.len() == 2
                && (shape[1] < 0 || shape[1] as usize == p.dim);
            if fits {
                Ok(())
            } else {
                Err(OnnxError::TensorMismatch {
                    file,
                    direction: "input",
                    tensor: PROPRIO_INPUT.into(),
                    expected: format!(
                        "float32 [batch, {}] (manifest proprio {})",
                        p.dim,
                        p.describe()
                    ),
                    found: vision
                        .describe_input(PROPRIO_INPUT)
                        .unwrap_or_else(|| "?".into()),
                })
            }
        }
    }
}

/// The observation's image as `wasd-onnx` sees it.
pub(crate) fn image_ref<'a>(obs: &Observation<'a>) -> ImageRef<'a> {
    ImageRef {
        height: obs.image.height,
        width: obs.image.width,
        channels: obs.image.channels,
        data: obs.image.data,
    }
}

impl TargetModel for OnnxTarget {
    fn info(&self) -> TargetInfo {
        TargetInfo {
            vocab_size: self.decoder_spec.vocab_size,
            supports_trees: true,
            exposes_hidden: self.decoder_spec.hidden_states,
        }
    }

    fn encode_image(&mut self, obs: &Observation<'_>) -> Result<PatchEmbeddings, BoxError> {
        self.timed(|s| {
            if let Some(p) = &s.proprio {
                p.check(&s.manifest.name, obs.proprio)?;
            }
            let tp = Instant::now();
            preprocess(&image_ref(obs), &s.image, &mut s.pixels)?;
            s.times.preprocess += tp.elapsed();
            let n_v = s.grid.0 * s.grid.1;
            if let Some(b) = s.batcher.clone().filter(|_| s.batch_vision) {
                let data = s.vision_batched(&b, obs.proprio)?;
                return Ok(PatchEmbeddings {
                    grid: s.grid,
                    width: s.hidden,
                    data,
                });
            }
            let (h, w) = (s.image.height, s.image.width);
            let t0 = Instant::now();
            let input = TensorRef::from_array_view(([1usize, 3, h, w], s.pixels.as_slice()))
                .map_err(|e| AdapterError::Onnx(s.vision.run_error(e)))?;
            let file = s.vision.path.clone();
            let outputs = match &s.proprio {
                None => s.vision.run(ort::inputs!["pixel_values" => input])?,
                Some(p) => {
                    let state = TensorRef::from_array_view(([1usize, p.dim], obs.proprio))
                        .map_err(|e| AdapterError::Onnx(s.vision.run_error(e)))?;
                    s.vision
                        .run(ort::inputs!["pixel_values" => input, PROPRIO_INPUT => state])?
                }
            };
            s.times.vision_run += t0.elapsed();
            let (shape, data) = outputs["image_features"]
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("image_features: {e}")))?;
            if data.len() != n_v * s.hidden {
                return Err(wasd_onnx::OnnxError::OutputShape {
                    file,
                    tensor: "image_features".into(),
                    expected: format!("[1, {n_v}, {}]", s.hidden),
                    found: shape.to_vec(),
                }
                .into());
            }
            Ok(PatchEmbeddings {
                grid: s.grid,
                width: s.hidden,
                data: data.to_vec(),
            })
        })
    }

    fn prefill(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
    ) -> Result<u32, BoxError> {
        self.timed(|s| s.prefill_impl(obs, patches))
    }

    fn score(&mut self, tree: &DraftTree, target_next: &mut Vec<u32>) -> Result<(), BoxError> {
        self.timed(|s| s.score_impl(tree, target_next))
    }

    fn supports_prefill_drafts(&self) -> bool {
        self.reuse.is_none()
    }

    fn prefill_scoring(
        &mut self,
        obs: &Observation<'_>,
        patches: &PatchEmbeddings,
        tree: &DraftTree,
        target_next: &mut Vec<u32>,
    ) -> Result<(), BoxError> {
        self.timed(|s| s.prefill_scoring_impl(obs, patches, tree, target_next))
    }

    fn commit(&mut self, kept: &[NodeId]) -> Result<(), BoxError> {
        self.timed(|s| s.commit_impl(kept))
    }

    fn hidden_rows(&self) -> Option<HiddenRows<'_>> {
        if self.rows_hidden.is_empty() {
            return None;
        }
        Some(HiddenRows {
            width: self.hidden,
            hidden: &self.rows_hidden,
            input_embeds: (!self.prefill_embeds.is_empty())
                .then_some(self.prefill_embeds.as_slice()),
            tokens: &self.rows_tokens,
        })
    }

    fn last_logits(&self) -> Option<&[f32]> {
        (!self.logits.is_empty()).then_some(self.logits.as_slice())
    }

    fn is_exact(&self) -> bool {
        self.reuse.is_none()
    }

    fn reused_prefill_rows(&self) -> usize {
        self.last_reuse.reused
    }

    fn reset_episode(&mut self) {
        self.forget_prefills();
    }

    fn has_episode_state(&self) -> bool {
        self.reuse.is_some()
    }

    fn take_episode(&mut self) -> Option<EpisodeState> {
        self.take_memory()
    }

    fn restore_episode(&mut self, state: EpisodeState) -> Result<(), BoxError> {
        self.restore_memory(state)
    }
}

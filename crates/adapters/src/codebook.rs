//! Codebook action codecs: UniVLA's latent-action codebook and ActionCodec's chunk codebook.
//!
//! Both map a fixed number of tokens (`tokens_per_action`: 4 for UniVLA, 16 for ActionCodec),
//! each one of `codebook_size` codes (16 / 2048) with id `token_offset + code` (UniVLA's
//! `<ACT_i>` = 32001 + i), to a whole **chunk** of continuous actions `[chunk, dims]` in
//! normalized units ([-1, 1]) through an ONNX decoder declared in the manifest
//! (`action.decoder`; contract in `docs/MODEL_CONTRACT.md` §10). The decoder's input `codes` is
//! int64 `[batch, tokens_per_action]` holding `token - token_offset`; its output `actions` is
//! float32 `[batch, chunk, dims]`.
//!
//! * [`ActionCodec::decode`] returns the chunk's **first** action, un-normalized with the
//!   selected statistics: UniVLA queries the policy every control step and executes one
//!   (temporally ensembled) action per query, and the loop's `decode` yields one action. The
//!   whole chunk is [`CodebookCodec::decode_chunk`] (un-normalized) or
//!   [`CodebookCodec::decode_chunk_normalized`] (raw decoder output), for temporal ensembling or
//!   chunked execution by the caller. Decoding is strict: every token must be a code token.
//! * [`ActionCodec::distance`] is measured in decoded-action space, because code ids are
//!   unordered and id distance means nothing: for position `p = prefix.len()`, both candidates
//!   are completed to a full token sequence `prefix ⊕ x ⊕ x … x` (the candidate repeated in every
//!   remaining position — a fixed, documented fill), both are decoded, and the distance is the
//!   max-abs (L∞) difference over the whole decoded chunk, in **normalized** action units (no
//!   un-normalization, so DoFs are comparable). It is 0 for equal tokens, symmetric, and `None`
//!   (the verifier then requires equality) when either candidate or any prefix token is not a
//!   code token, when the position is past the action, or when the decoder fails. Decoded
//!   chunks are memoized by their filled token sequence (a function of `(prefix, token)`), so
//!   the verifier's repeated queries for the same tree node run the decoder once.
//! * [`ActionCodec::encode`] is an error: a codebook is not invertible without the tokenizer's
//!   encoder (UniVLA's latent action model runs on frame pairs, ActionCodec's Perceiver encoder
//!   on whole chunks), and neither is part of the policy.
//!
//! The ONNX session needs `&mut`, the trait takes `&self`: the session sits behind a
//! [`Mutex`], so the codec is `Send + Sync` and calls are serialized.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use ort::value::TensorRef;
use wasd_onnx::manifest::{Dim, Manifest};
use wasd_onnx::{Model, OnnxError, RuntimeOptions};
use wasd_spec_loop::{ActionCodec, CodecError, NormStats};

use crate::codec::norm_stats_from_spec;
use crate::AdapterError;

/// Decoded chunks kept by the distance cache before it is emptied.
pub const CACHE_CAPACITY: usize = 4096;

/// Which codebook tokenizer a [`CodebookCodec`] models.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CodebookKind {
    /// UniVLA's latent actions (`univla_codebook`): 4 tokens of 16 codes, decoded by the
    /// action head into a `[W, 7]` chunk.
    UniVla,
    /// ActionCodec's VQ chunk tokens (`actioncodec_chunk`): 16 tokens of 2048 codes, decoded by
    /// the Perceiver decoder into a `[freq × duration, 7]` chunk.
    ActionCodecChunk,
}

impl CodebookKind {
    /// The manifest's `action.codec` string.
    pub fn codec_name(self) -> &'static str {
        match self {
            CodebookKind::UniVla => "univla_codebook",
            CodebookKind::ActionCodecChunk => "actioncodec_chunk",
        }
    }

    /// The kind for a manifest `action.codec` string.
    pub fn from_codec_name(name: &str) -> Option<Self> {
        match name {
            "univla_codebook" => Some(CodebookKind::UniVla),
            "actioncodec_chunk" => Some(CodebookKind::ActionCodecChunk),
            _ => None,
        }
    }
}

#[derive(Default)]
struct ChunkCache {
    map: HashMap<Vec<u32>, Arc<[f32]>>,
}

/// A codebook action codec with its ONNX decoder (see the module docs).
pub struct CodebookCodec {
    kind: CodebookKind,
    token_offset: u32,
    codebook_size: u32,
    tokens_per_action: usize,
    dims: usize,
    chunk: usize,
    norm: Option<NormStats>,
    decoder_path: PathBuf,
    decoder: Mutex<Model>,
    cache: Mutex<ChunkCache>,
    runs: AtomicU64,
}

impl std::fmt::Debug for CodebookCodec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CodebookCodec")
            .field("kind", &self.kind)
            .field("token_offset", &self.token_offset)
            .field("codebook_size", &self.codebook_size)
            .field("tokens_per_action", &self.tokens_per_action)
            .field("dims", &self.dims)
            .field("chunk", &self.chunk)
            .field("decoder", &self.decoder_path)
            .finish()
    }
}

impl CodebookCodec {
    /// Loads a codec directory (`manifest.json` of kind `action_codec`, or a target directory
    /// whose `action` section is a codebook codec) with the manifest's default statistics (none:
    /// normalized actions).
    pub fn load(dir: &Path) -> Result<Self, AdapterError> {
        Self::load_with(dir, None, &RuntimeOptions::default())
    }

    /// Like [`CodebookCodec::load`], un-normalizing with `unnorm_key`.
    pub fn load_with(
        dir: &Path,
        unnorm_key: Option<&str>,
        opts: &RuntimeOptions,
    ) -> Result<Self, AdapterError> {
        let m = Manifest::load(dir)?;
        Self::from_manifest(&m, unnorm_key, opts)
    }

    /// Builds the codec from a manifest's `action` section (`univla_codebook` or
    /// `actioncodec_chunk`), loading `action.decoder` relative to the manifest's directory and
    /// validating it against `tensors.<decoder>`.
    pub fn from_manifest(
        m: &Manifest,
        unnorm_key: Option<&str>,
        opts: &RuntimeOptions,
    ) -> Result<Self, AdapterError> {
        let a = m.section(&m.action, "action")?;
        let kind = CodebookKind::from_codec_name(&a.codec).ok_or_else(|| {
            m.error(format!(
                "action codec `{}` is not a codebook codec (univla_codebook, actioncodec_chunk)",
                a.codec
            ))
        })?;
        let need = |what: &str| m.error(format!("action.{what} is required for {}", a.codec));
        let token_offset = a.token_offset.ok_or_else(|| need("token_offset"))?;
        let codebook_size = a.codebook_size.ok_or_else(|| need("codebook_size"))?;
        let tokens_per_action = a
            .tokens_per_action
            .ok_or_else(|| need("tokens_per_action"))?;
        let decoder_file = a.decoder.as_deref().ok_or_else(|| need("decoder"))?;
        if codebook_size == 0 || tokens_per_action == 0 || a.dims == 0 {
            return Err(m
                .error("action.codebook_size, tokens_per_action and dims must be positive")
                .into());
        }
        let codebook_size = u32::try_from(codebook_size)
            .ok()
            .filter(|&k| token_offset.checked_add(k).is_some())
            .ok_or_else(|| m.error("action.token_offset + codebook_size overflows u32 ids"))?;

        let name = Path::new(decoder_file)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or(decoder_file);
        let table = m
            .tensors
            .get(decoder_file)
            .or_else(|| m.tensors.get(name))
            .ok_or_else(|| m.error(format!("`tensors.{decoder_file}` is required")))?;
        let input = table.inputs.iter().find(|t| t.name == "codes");
        let output = table.outputs.iter().find(|t| t.name == "actions");
        let (Some(input), Some(output)) = (input, output) else {
            return Err(m
                .error(format!(
                    "`tensors.{decoder_file}` must declare input `codes` and output `actions`"
                ))
                .into());
        };
        if input.dtype != "int64"
            || input.shape.len() != 2
            || input.shape[1] != Dim::Fixed(tokens_per_action as u64)
        {
            return Err(m
                .error(format!(
                    "{decoder_file}: input `codes` is declared {}, expected int64 [batch, {tokens_per_action}]",
                    input.describe()
                ))
                .into());
        }
        let chunk = match (output.dtype.as_str(), output.shape.as_slice()) {
            ("float32", [_, Dim::Fixed(c), Dim::Fixed(d)]) if *d as usize == a.dims && *c > 0 => {
                *c as usize
            }
            _ => {
                return Err(m
                    .error(format!(
                        "{decoder_file}: output `actions` is declared {}, expected float32 [batch, chunk, {}]",
                        output.describe(),
                        a.dims
                    ))
                    .into())
            }
        };
        if let Some(declared) = raw_chunk(m) {
            if declared != chunk {
                return Err(m
                    .error(format!(
                        "action.chunk is {declared} but `actions` has {chunk} steps"
                    ))
                    .into());
            }
        }
        let norm = norm_stats_from_spec(a, unnorm_key)?;
        if let Some(s) = &norm {
            s.validate(a.dims)?;
        }
        let decoder_path = m.dir.join(decoder_file);
        let model = Model::load(&decoder_path, "action decoder", Some(table), opts)?;
        Ok(CodebookCodec {
            kind,
            token_offset,
            codebook_size,
            tokens_per_action,
            dims: a.dims,
            chunk,
            norm,
            decoder_path,
            decoder: Mutex::new(model),
            cache: Mutex::new(ChunkCache::default()),
            runs: AtomicU64::new(0),
        })
    }

    /// Which tokenizer this is.
    pub fn kind(&self) -> CodebookKind {
        self.kind
    }

    /// Token id of code 0.
    pub fn token_offset(&self) -> u32 {
        self.token_offset
    }

    /// Number of codes.
    pub fn codebook_size(&self) -> u32 {
        self.codebook_size
    }

    /// Steps in a decoded chunk.
    pub fn chunk_len(&self) -> usize {
        self.chunk
    }

    /// The un-normalization statistics, if any.
    pub fn norm(&self) -> Option<&NormStats> {
        self.norm.as_ref()
    }

    /// The decoder file.
    pub fn decoder_path(&self) -> &Path {
        &self.decoder_path
    }

    /// Decoder runs so far (one per batch; memoized distance queries do not run it).
    pub fn decoder_runs(&self) -> u64 {
        self.runs.load(Ordering::Relaxed)
    }

    /// Empties the distance cache.
    pub fn clear_cache(&self) {
        self.cache
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .map
            .clear();
    }

    /// Checks a full action's tokens: the right count, all code tokens.
    pub fn check_tokens(&self, tokens: &[u32]) -> Result<(), CodecError> {
        if tokens.len() != self.tokens_per_action {
            return Err(CodecError::WrongTokenCount {
                expected: self.tokens_per_action,
                got: tokens.len(),
            });
        }
        for (position, &token) in tokens.iter().enumerate() {
            if !self.is_action_token(token) {
                return Err(CodecError::NotAnActionToken {
                    token,
                    position,
                    lo: self.token_offset,
                    hi: self.token_offset + self.codebook_size - 1,
                });
            }
        }
        Ok(())
    }

    /// The decoder's raw output for one action's tokens: the chunk in normalized units,
    /// row-major `[chunk, dims]`.
    pub fn decode_chunk_normalized(&self, tokens: &[u32]) -> Result<Vec<f32>, AdapterError> {
        self.check_tokens(tokens)?;
        let mut out = self.run(&[tokens])?;
        Ok(out.pop().expect("one row per sequence"))
    }

    /// The whole decoded chunk, `chunk` actions of `dims` values, un-normalized with the
    /// selected statistics (normalized without).
    pub fn decode_chunk(&self, tokens: &[u32]) -> Result<Vec<Vec<f64>>, AdapterError> {
        let raw = self.decode_chunk_normalized(tokens)?;
        raw.chunks_exact(self.dims)
            .map(|row| self.finish_action(row).map_err(AdapterError::from))
            .collect()
    }

    /// Un-normalizes one normalized action in place (`a = 0.5 (n + 1)(q99 − q01) + q01` on
    /// masked DoFs, OpenVLA's formula); identity without statistics.
    pub fn unnormalize(&self, normalized: &mut [f64]) {
        if let Some(s) = &self.norm {
            for (i, v) in normalized.iter_mut().enumerate() {
                if s.mask[i] {
                    *v = 0.5 * (*v + 1.0) * (s.q99[i] - s.q01[i]) + s.q01[i];
                }
            }
        }
    }

    fn finish_action(&self, row: &[f32]) -> Result<Vec<f64>, CodecError> {
        let mut a: Vec<f64> = row.iter().map(|&x| x as f64).collect();
        if let Some((index, &value)) = a.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(CodecError::NonFinite { index, value });
        }
        self.unnormalize(&mut a);
        Ok(a)
    }

    /// `prefix ⊕ x ⊕ x …`: the full sequence the distance decodes for candidate `x`.
    fn filled(&self, prefix: &[u32], x: u32) -> Vec<u32> {
        let mut seq = Vec::with_capacity(self.tokens_per_action);
        seq.extend_from_slice(prefix);
        seq.resize(self.tokens_per_action, x);
        seq
    }

    /// Decoded (normalized) chunks for full sequences, through the cache; misses run in one
    /// batch.
    fn cached_chunks(&self, seqs: &[Vec<u32>]) -> Result<Vec<Arc<[f32]>>, OnnxError> {
        let mut found: Vec<Option<Arc<[f32]>>> = {
            let cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            seqs.iter().map(|s| cache.map.get(s).cloned()).collect()
        };
        let mut misses: Vec<usize> = (0..seqs.len()).filter(|&i| found[i].is_none()).collect();
        // Equal sequences in one call decode once.
        misses.dedup_by(|a, b| seqs[*a] == seqs[*b]);
        if !misses.is_empty() {
            let batch: Vec<&[u32]> = misses.iter().map(|&i| seqs[i].as_slice()).collect();
            let rows = self.run(&batch)?;
            let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            if cache.map.len() + rows.len() > CACHE_CAPACITY {
                cache.map.clear();
            }
            for (&i, row) in misses.iter().zip(rows) {
                let row: Arc<[f32]> = row.into();
                cache.map.insert(seqs[i].clone(), row.clone());
                found[i] = Some(row);
            }
            for (i, slot) in found.iter_mut().enumerate() {
                if slot.is_none() {
                    *slot = cache.map.get(&seqs[i]).cloned();
                }
            }
        }
        Ok(found
            .into_iter()
            .map(|c| c.expect("every sequence decoded"))
            .collect())
    }

    /// Runs the decoder on full, checked token sequences; one `[chunk * dims]` row each.
    fn run(&self, seqs: &[&[u32]]) -> Result<Vec<Vec<f32>>, OnnxError> {
        let n = self.tokens_per_action;
        let codes: Vec<i64> = seqs
            .iter()
            .flat_map(|s| s.iter().map(|&t| (t - self.token_offset) as i64))
            .collect();
        let mut model = self.decoder.lock().unwrap_or_else(|e| e.into_inner());
        let input = TensorRef::from_array_view(([seqs.len(), n], codes.as_slice()))
            .map_err(|e| model.run_error(e))?;
        let file = model.path.clone();
        let outputs = model.run(ort::inputs!["codes" => input])?;
        self.runs.fetch_add(1, Ordering::Relaxed);
        let (shape, data) = outputs["actions"]
            .try_extract_tensor::<f32>()
            .map_err(|e| OnnxError::Run {
                file: file.clone(),
                reason: format!("output `actions`: {e}"),
            })?;
        let per = self.chunk * self.dims;
        if data.len() != seqs.len() * per {
            return Err(OnnxError::OutputShape {
                file,
                tensor: "actions".into(),
                expected: format!("[{}, {}, {}]", seqs.len(), self.chunk, self.dims),
                found: shape.to_vec(),
            });
        }
        Ok(data.chunks_exact(per).map(<[f32]>::to_vec).collect())
    }
}

impl ActionCodec for CodebookCodec {
    fn tokens_per_action(&self) -> usize {
        self.tokens_per_action
    }

    fn action_dim(&self) -> usize {
        self.dims
    }

    #[inline]
    fn is_action_token(&self, token: u32) -> bool {
        token >= self.token_offset && token - self.token_offset < self.codebook_size
    }

    /// L∞ over the decoded chunks of `prefix ⊕ a ⊕ a…` and `prefix ⊕ b ⊕ b…`, normalized units
    /// (module docs).
    fn distance(&self, prefix: &[u32], a: u32, b: u32) -> Option<f64> {
        if prefix.len() >= self.tokens_per_action
            || !self.is_action_token(a)
            || !self.is_action_token(b)
            || prefix.iter().any(|&t| !self.is_action_token(t))
        {
            return None;
        }
        if a == b {
            return Some(0.0);
        }
        let chunks = self
            .cached_chunks(&[self.filled(prefix, a), self.filled(prefix, b)])
            .ok()?;
        let d = chunks[0]
            .iter()
            .zip(chunks[1].iter())
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .fold(0.0, f64::max);
        d.is_finite().then_some(d)
    }

    fn distance_unit(&self) -> &'static str {
        "decoded action (L∞)"
    }

    /// Codebook tokens encode the chunk jointly: no position is one DoF.
    fn dof_of_position(&self, _position: usize) -> Option<usize> {
        None
    }

    /// The chunk's first action, un-normalized (module docs). A decoder failure is a
    /// `CodecError::Decoder` naming the decoder file.
    fn decode(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError> {
        self.check_tokens(tokens)?;
        let rows = self.run(&[tokens]).map_err(|e| {
            CodecError::Decoder(format!(
                "codebook decoder {} failed: {e}",
                self.decoder_path.display()
            ))
        })?;
        self.finish_action(&rows[0][..self.dims])
    }

    /// Always an error after checking the action: a codebook is not invertible without the
    /// tokenizer's encoder, which the policy does not ship.
    fn encode(&self, action: &[f64]) -> Result<Vec<u32>, CodecError> {
        if action.len() != self.dims {
            return Err(CodecError::WrongActionDim {
                expected: self.dims,
                got: action.len(),
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(CodecError::NonFinite { index, value });
        }
        Err(CodecError::Unsupported(format!(
            "{} cannot encode: a codebook is not invertible without the tokenizer's encoder \
             (not part of the policy)",
            self.kind.codec_name()
        )))
    }
}

/// `action.chunk` of the manifest.
fn raw_chunk(m: &Manifest) -> Option<usize> {
    m.action.as_ref()?.chunk
}

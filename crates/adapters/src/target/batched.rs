//! [`OnnxTarget`]'s vision-encoder and decoder calls through a shared [`Batcher`]: one row per
//! request, rows of equal shapes only (see [`crate::batch`]).

use std::borrow::Cow;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use ort::session::SessionInputValue;
use ort::value::{DynValue, Tensor, TensorRef};
use wasd_onnx::manifest::PROPRIO_INPUT;
use wasd_onnx::Model;

use super::OnnxTarget;
use crate::batch::{Batcher, Inputs, Key, Outputs};
use crate::AdapterError;

/// Is the first dimension of input `name` dynamic (a batch axis)?
fn batch_axis(model: &Model, name: &str) -> bool {
    model
        .input_shape(name)
        .is_some_and(|(_, dims)| dims.first().is_some_and(|&d| d < 0))
}

fn state(what: &str, e: impl std::fmt::Display) -> AdapterError {
    AdapterError::State(format!("{what}: {e}"))
}

fn wrong_row() -> AdapterError {
    AdapterError::State("a batched call got a row of another kind".into())
}

/// The rows' slices one after the other (borrowed for a single row).
fn concat<'a, T: Clone>(rows: &[&'a [T]]) -> Cow<'a, [T]> {
    match rows {
        [one] => Cow::Borrowed(one),
        _ => Cow::Owned(rows.concat()),
    }
}

/// Shapes a decoder pass needs.
struct DecoderDims {
    t: usize,
    p: usize,
    hidden: usize,
    vocab: usize,
    kv_heads: usize,
    head_dim: usize,
}

/// The vision encoder and decoder a batcher runs its groups on.
pub(crate) struct Sessions {
    vision: Model,
    decoder: Model,
}

/// Runs `f` on a free replica (the first one, waiting, when all are busy).
fn with_sessions<R>(pool: &[Mutex<Sessions>], f: impl FnOnce(&mut Sessions) -> R) -> R {
    for m in pool {
        if let Ok(mut g) = m.try_lock() {
            return f(&mut g);
        }
    }
    let mut g = pool[0].lock().unwrap_or_else(|e| e.into_inner());
    f(&mut g)
}

impl OnnxTarget {
    /// Lets this target's vision-encoder and decoder calls run batched with those of every
    /// other target sharing `batcher` (`None`, the default: every call alone). The batcher
    /// runs them on sessions of its own, loaded from the first target that joins it (one
    /// replica per core, at most 4); a target of other model files, or a model whose batch
    /// dimension is fixed (an export with batch 1), keeps running alone.
    pub fn set_batcher(&mut self, batcher: Option<Arc<Batcher>>) {
        let pool = batcher.as_ref().and_then(|b| {
            b.sessions
                .get_or_init(|| self.load_sessions(b.replicas()))
                .as_ref()
                .ok()
        });
        let same = |m: &Model, own: &Model| m.path == own.path;
        let fits = pool.and_then(|p| p.first()).is_some_and(|m| {
            let m = m.lock().unwrap_or_else(|e| e.into_inner());
            same(&m.vision, &self.vision) && same(&m.decoder, &self.decoder)
        });
        self.batch_vision = fits && batch_axis(&self.vision, "pixel_values");
        self.batch_decoder = fits && batch_axis(&self.decoder, "inputs_embeds");
        self.batcher = batcher;
    }

    fn load_sessions(&self, replicas: usize) -> Result<Vec<Mutex<Sessions>>, String> {
        let m = &self.manifest;
        let load = |role: &str| -> Result<Model, String> {
            let path = m.require_file(role).map_err(|e| e.to_string())?;
            Model::load(&path, role, m.tensors_of(role), &self.opts).map_err(|e| e.to_string())
        };
        (0..replicas)
            .map(|_| {
                Ok(Mutex::new(Sessions {
                    vision: load("vision_encoder")?,
                    decoder: load("decoder")?,
                }))
            })
            .collect()
    }

    /// The batcher's sessions (set when this target batches anything).
    fn pool(batcher: &Batcher) -> Result<&[Mutex<Sessions>], AdapterError> {
        match batcher.sessions.get() {
            Some(Ok(p)) if !p.is_empty() => Ok(p),
            _ => Err(AdapterError::State("the batcher has no sessions".into())),
        }
    }

    /// Which calls go through the batcher: (vision encoder, decoder).
    pub fn batched_stages(&self) -> (bool, bool) {
        (self.batch_vision, self.batch_decoder)
    }

    /// The vision encoder's features for the preprocessed `self.pixels`, through the batcher.
    pub(super) fn vision_batched(
        &mut self,
        batcher: &Batcher,
        proprio: &[f32],
    ) -> Result<Vec<f32>, AdapterError> {
        let (h, w) = (self.image.height, self.image.width);
        let per_row = self.grid.0 * self.grid.1 * self.hidden;
        let proprio_dim = self.proprio.as_ref().map(|p| p.dim);
        let inputs = Inputs::Vision {
            pixels: std::mem::take(&mut self.pixels),
            proprio: if proprio_dim.is_some() {
                proprio.to_vec()
            } else {
                Vec::new()
            },
        };
        let pool = Self::pool(batcher)?;
        let t0 = Instant::now();
        let (back, out) = batcher.submit(Key::Vision, inputs, |rows| {
            with_sessions(pool, |s| {
                run_vision(&mut s.vision, rows, (h, w), proprio_dim, per_row)
            })
        });
        self.times.vision_run += t0.elapsed();
        if let Inputs::Vision { pixels, .. } = back {
            self.pixels = pixels;
        }
        match out? {
            Outputs::Vision { features } => Ok(features),
            Outputs::Decoder { .. } => Err(wrong_row()),
        }
    }

    /// [`OnnxTarget::run_decoder`] through the batcher: the same outputs in the same places.
    pub(super) fn decoder_batched(
        &mut self,
        batcher: &Batcher,
        embeds: &[f32],
        t: usize,
        last_rows: usize,
    ) -> Result<(), AdapterError> {
        let dims = DecoderDims {
            t,
            p: self.cache.len(),
            hidden: self.hidden,
            vocab: self.decoder_spec.vocab_size,
            kv_heads: self.decoder_spec.num_kv_heads,
            head_dim: self.decoder_spec.head_dim,
        };
        let inputs = Inputs::Decoder {
            embeds: embeds.to_vec(),
            bias: std::mem::take(&mut self.bias),
            positions: std::mem::take(&mut self.positions),
            past: self.cache.take_values(),
        };
        let key = Key::Decoder {
            new: t,
            past: dims.p,
        };
        let hidden_states = self.decoder_spec.hidden_states;
        let pool = Self::pool(batcher)?;
        let cache = &self.cache;
        let t0 = Instant::now();
        let (back, out) = batcher.submit(key, inputs, |rows| {
            with_sessions(pool, |s| {
                run_decoder_rows(
                    &mut s.decoder,
                    (&cache.input_names, &cache.output_names),
                    rows,
                    &dims,
                    hidden_states,
                )
            })
        });
        self.times.decoder_run += t0.elapsed();
        self.times.decoder_passes += 1;
        if let Inputs::Decoder {
            bias,
            positions,
            past,
            ..
        } = back
        {
            self.bias = bias;
            self.positions = positions;
            self.cache.restore_values(past);
        }
        let (logits, hidden, present) = match out? {
            Outputs::Decoder {
                logits,
                hidden,
                present,
            } => (logits, hidden, present),
            Outputs::Vision { .. } => return Err(wrong_row()),
        };
        let v = dims.vocab;
        self.logits.clear();
        self.logits
            .extend_from_slice(&logits[(t - last_rows.min(t)) * v..]);
        self.scored_hidden.clear();
        if hidden.len() == t * self.hidden {
            self.scored_hidden.extend_from_slice(&hidden);
        }
        self.cache.set_pending(present, t)
    }
}

/// One vision-encoder call over `rows` (pixels `[3, h, w]` and robot state each).
fn run_vision(
    model: &mut Model,
    rows: &[Inputs],
    (h, w): (usize, usize),
    proprio_dim: Option<usize>,
    per_row: usize,
) -> Result<Vec<Outputs>, AdapterError> {
    let b = rows.len();
    let mut pixels = Vec::with_capacity(b);
    let mut states = Vec::with_capacity(b);
    for r in rows {
        let Inputs::Vision { pixels: p, proprio } = r else {
            return Err(wrong_row());
        };
        pixels.push(p.as_slice());
        states.push(proprio.as_slice());
    }
    let (px, st) = (concat(&pixels), concat(&states));
    let run_err = |m: &Model, e: ort::Error| AdapterError::Onnx(m.run_error(e));
    let input = TensorRef::from_array_view(([b, 3, h, w], &*px)).map_err(|e| run_err(model, e))?;
    let file = model.path.clone();
    let outputs = match proprio_dim {
        None => model.run(ort::inputs!["pixel_values" => input])?,
        Some(d) => {
            let s = TensorRef::from_array_view(([b, d], &*st)).map_err(|e| run_err(model, e))?;
            model.run(ort::inputs!["pixel_values" => input, PROPRIO_INPUT => s])?
        }
    };
    let (shape, data) = outputs["image_features"]
        .try_extract_tensor::<f32>()
        .map_err(|e| state("image_features", e))?;
    if data.len() != b * per_row {
        return Err(wasd_onnx::OnnxError::OutputShape {
            file,
            tensor: "image_features".into(),
            expected: format!("{b} rows of {per_row} values"),
            found: shape.to_vec(),
        }
        .into());
    }
    Ok(data
        .chunks_exact(per_row)
        .map(|c| Outputs::Vision {
            features: c.to_vec(),
        })
        .collect())
}

/// One row's decoder inputs, checked against its group's shape.
struct DecoderRow<'a> {
    embeds: &'a [f32],
    bias: &'a [f32],
    positions: &'a [i64],
    past: &'a [DynValue],
}

/// The rows' inputs, each checked to have the group's shape `d` and `n_past` cache tensors.
fn decoder_rows<'a>(
    rows: &'a [Inputs],
    d: &DecoderDims,
    n_past: usize,
) -> Result<Vec<DecoderRow<'a>>, AdapterError> {
    let (t, p, h) = (d.t, d.p, d.hidden);
    rows.iter()
        .map(|r| {
            let Inputs::Decoder {
                embeds,
                bias,
                positions,
                past,
            } = r
            else {
                return Err(wrong_row());
            };
            if embeds.len() != t * h
                || bias.len() != t * (p + t)
                || positions.len() != t
                || past.len() != n_past
            {
                return Err(AdapterError::State(
                    "a batched decoder row does not have its group's shape".into(),
                ));
            }
            Ok(DecoderRow {
                embeds,
                bias,
                positions,
                past,
            })
        })
        .collect()
}

/// The cache of every row, layer by layer, as one `[b, kv, p, d]` tensor per layer.
fn stack_caches(
    rows: &[DecoderRow<'_>],
    d: &DecoderDims,
    n_past: usize,
) -> Result<Vec<DynValue>, AdapterError> {
    let b = rows.len();
    let layer_len = d.kv_heads * d.p * d.head_dim;
    let mut stacked = Vec::with_capacity(n_past);
    for k in 0..n_past {
        let mut data = Vec::with_capacity(b * layer_len);
        for row in rows {
            let (_, v) = row.past[k]
                .try_extract_tensor::<f32>()
                .map_err(|e| state("KV tensor", e))?;
            if v.len() != layer_len {
                return Err(AdapterError::State(format!(
                    "KV tensor has {} values, expected {layer_len}",
                    v.len()
                )));
            }
            data.extend_from_slice(v);
        }
        let shape = [b, d.kv_heads, d.p, d.head_dim];
        stacked.push(
            Tensor::<f32>::from_array((shape, data))
                .map_err(|e| state("KV tensor", e))?
                .into_dyn(),
        );
    }
    Ok(stacked)
}

/// One row's logits and hidden states (empty when not asked for or absent).
type LogitsHidden = (Vec<f32>, Vec<f32>);

/// Each row's logits and (when asked for and present) hidden states, cut from the batch.
fn split_logits_hidden(
    outputs: &ort::session::SessionOutputs<'_>,
    file: std::path::PathBuf,
    b: usize,
    d: &DecoderDims,
    hidden_states: bool,
) -> Result<Vec<LogitsHidden>, AdapterError> {
    let (t, h, v) = (d.t, d.hidden, d.vocab);
    let (shape, logits) = outputs["logits"]
        .try_extract_tensor::<f32>()
        .map_err(|e| state("logits", e))?;
    if logits.len() != b * t * v {
        return Err(wasd_onnx::OnnxError::OutputShape {
            file,
            tensor: "logits".into(),
            expected: format!("[{b}, {t}, {v}]"),
            found: shape.to_vec(),
        }
        .into());
    }
    let hidden: Option<&[f32]> = match outputs.get("hidden_states") {
        Some(hv) if hidden_states => Some(
            hv.try_extract_tensor::<f32>()
                .map_err(|e| state("hidden_states", e))?
                .1,
        )
        .filter(|hs| hs.len() == b * t * h),
        _ => None,
    };
    Ok((0..b)
        .map(|i| {
            let hs = hidden.map_or_else(Vec::new, |hs| hs[i * t * h..(i + 1) * t * h].to_vec());
            (logits[i * t * v..(i + 1) * t * v].to_vec(), hs)
        })
        .collect())
}

/// Each row's present KV tensors `[1, kv, p + t, d]`, cut from the batch (a single row's
/// outputs are moved as they are).
fn split_presents(
    outputs: &mut ort::session::SessionOutputs<'_>,
    out_names: &[String],
    b: usize,
    d: &DecoderDims,
) -> Result<Vec<Vec<DynValue>>, AdapterError> {
    let present_len = d.kv_heads * (d.p + d.t) * d.head_dim;
    let mut presents: Vec<Vec<DynValue>> = (0..b).map(|_| Vec::new()).collect();
    for name in out_names {
        let value = outputs
            .remove(name.as_str())
            .ok_or_else(|| AdapterError::State(format!("decoder produced no `{name}`")))?;
        if b == 1 {
            presents[0].push(value);
            continue;
        }
        let (_, data) = value
            .try_extract_tensor::<f32>()
            .map_err(|e| state("KV tensor", e))?;
        if data.len() != b * present_len {
            return Err(AdapterError::State(format!(
                "`{name}` has {} values, expected {}",
                data.len(),
                b * present_len
            )));
        }
        for (i, row) in presents.iter_mut().enumerate() {
            let slice = data[i * present_len..(i + 1) * present_len].to_vec();
            let shape = [1usize, d.kv_heads, d.p + d.t, d.head_dim];
            row.push(
                Tensor::<f32>::from_array((shape, slice))
                    .map_err(|e| state("KV tensor", e))?
                    .into_dyn(),
            );
        }
    }
    Ok(presents)
}

/// One decoder call over `rows` of `t` new positions after `p` cached ones each.
fn run_decoder_rows(
    model: &mut Model,
    (in_names, out_names): (&[String], &[String]),
    rows: &[Inputs],
    d: &DecoderDims,
    hidden_states: bool,
) -> Result<Vec<Outputs>, AdapterError> {
    let b = rows.len();
    let (t, p, h) = (d.t, d.p, d.hidden);
    let rows = decoder_rows(rows, d, in_names.len())?;
    let stacked = if b > 1 {
        stack_caches(&rows, d, in_names.len())?
    } else {
        Vec::new()
    };
    let embeds = concat(&rows.iter().map(|r| r.embeds).collect::<Vec<_>>());
    let bias = concat(&rows.iter().map(|r| r.bias).collect::<Vec<_>>());
    let positions = concat(&rows.iter().map(|r| r.positions).collect::<Vec<_>>());
    let run_err = |m: &Model, e: ort::Error| AdapterError::Onnx(m.run_error(e));
    let embeds_t =
        TensorRef::from_array_view(([b, t, h], &*embeds)).map_err(|e| run_err(model, e))?;
    let bias_t =
        TensorRef::from_array_view(([b, 1, t, p + t], &*bias)).map_err(|e| run_err(model, e))?;
    let pos_t = TensorRef::from_array_view(([b, t], &*positions)).map_err(|e| run_err(model, e))?;
    let mut inputs: Vec<(Cow<'_, str>, SessionInputValue<'_>)> =
        Vec::with_capacity(3 + in_names.len());
    inputs.push(("inputs_embeds".into(), embeds_t.into()));
    inputs.push(("attention_bias".into(), bias_t.into()));
    inputs.push(("position_ids".into(), pos_t.into()));
    for (k, name) in in_names.iter().enumerate() {
        let value = if b > 1 { &stacked[k] } else { &rows[0].past[k] };
        inputs.push((name.as_str().into(), value.into()));
    }
    let file = model.path.clone();
    let mut outputs = model.run(inputs)?;
    let logits_hidden = split_logits_hidden(&outputs, file, b, d, hidden_states)?;
    let presents = split_presents(&mut outputs, out_names, b, d)?;
    Ok(logits_hidden
        .into_iter()
        .zip(presents)
        .map(|((logits, hidden), present)| Outputs::Decoder {
            logits,
            hidden,
            present,
        })
        .collect())
}

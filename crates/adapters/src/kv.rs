//! A decoder's KV cache held as ONNX Runtime values between passes.
//!
//! `present.{i}.*` outputs are moved (not copied) into the cache when every scored position is
//! kept (prefill, autoregressive steps, fully accepted chains). After a partial acceptance the
//! kept columns — the cached prefix plus the accepted path's nodes, in path order — are gathered
//! into new tensors: one host copy of the kept cache, counted in [`KvCache::gathers`].

use ort::session::SessionOutputs;
use ort::value::{DynValue, Tensor};

use crate::AdapterError;

/// Per-layer key/value tensors `[1, kv_heads, len, head_dim]`.
pub struct KvCache {
    layers: usize,
    kv_heads: usize,
    head_dim: usize,
    len: usize,
    values: Vec<DynValue>,
    pending: Vec<DynValue>,
    pending_new: usize,
    /// Input names, `past_key_values.{i}.key` / `.value`, interleaved.
    pub input_names: Vec<String>,
    /// Output names, `present.{i}.key` / `.value`, interleaved.
    pub output_names: Vec<String>,
    gathers: u64,
    moves: u64,
}

impl std::fmt::Debug for KvCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("KvCache")
            .field("layers", &self.layers)
            .field("len", &self.len)
            .finish()
    }
}

fn empty(kv_heads: usize, head_dim: usize) -> Result<DynValue, AdapterError> {
    Tensor::<f32>::from_array(([1usize, kv_heads, 0, head_dim], Vec::<f32>::new()))
        .map(|t| t.into_dyn())
        .map_err(|e| AdapterError::State(format!("cannot create an empty KV tensor: {e}")))
}

impl KvCache {
    /// An empty cache for `layers` layers.
    pub fn new(layers: usize, kv_heads: usize, head_dim: usize) -> Result<Self, AdapterError> {
        let mut input_names = Vec::with_capacity(2 * layers);
        let mut output_names = Vec::with_capacity(2 * layers);
        for i in 0..layers {
            for kind in ["key", "value"] {
                input_names.push(format!("past_key_values.{i}.{kind}"));
                output_names.push(format!("present.{i}.{kind}"));
            }
        }
        let mut c = KvCache {
            layers,
            kv_heads,
            head_dim,
            len: 0,
            values: Vec::new(),
            pending: Vec::new(),
            pending_new: 0,
            input_names,
            output_names,
            gathers: 0,
            moves: 0,
        };
        c.reset()?;
        Ok(c)
    }

    /// Empties the cache.
    pub fn reset(&mut self) -> Result<(), AdapterError> {
        self.values.clear();
        for _ in 0..2 * self.layers {
            self.values.push(empty(self.kv_heads, self.head_dim)?);
        }
        self.pending.clear();
        self.pending_new = 0;
        self.len = 0;
        Ok(())
    }

    /// Cached positions.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The cache values in input order (for `ort::inputs!`-style input lists).
    pub fn values(&self) -> &[DynValue] {
        &self.values
    }

    /// Moves the cached values out, for a pass run elsewhere (a batched call); put them back
    /// with [`KvCache::restore_values`] before the next commit.
    pub fn take_values(&mut self) -> Vec<DynValue> {
        std::mem::take(&mut self.values)
    }

    /// Puts back the values [`KvCache::take_values`] moved out.
    pub fn restore_values(&mut self, values: Vec<DynValue>) {
        self.values = values;
    }

    /// Sets the `present.*` values (in [`KvCache::output_names`] order) of a pass over `new`
    /// positions run elsewhere (one row of a batched call) as the pending slot.
    pub fn set_pending(&mut self, values: Vec<DynValue>, new: usize) -> Result<(), AdapterError> {
        if values.len() != 2 * self.layers {
            return Err(AdapterError::State(format!(
                "a batched pass returned {} KV tensors, expected {}",
                values.len(),
                2 * self.layers
            )));
        }
        self.pending = values;
        self.pending_new = new;
        Ok(())
    }

    /// Moves the `present.*` outputs of a pass over `new` positions into the pending slot.
    pub fn take_pending(
        &mut self,
        outputs: &mut SessionOutputs<'_>,
        new: usize,
    ) -> Result<(), AdapterError> {
        self.pending.clear();
        for name in &self.output_names {
            let v = outputs
                .remove(name.as_str())
                .ok_or_else(|| AdapterError::State(format!("decoder produced no `{name}`")))?;
            self.pending.push(v);
        }
        self.pending_new = new;
        Ok(())
    }

    /// Keeps every pending position (prefill, AR steps, fully accepted chains): a move.
    pub fn commit_all(&mut self) -> Result<(), AdapterError> {
        if self.pending.len() != 2 * self.layers {
            return Err(AdapterError::State("commit without a scored pass".into()));
        }
        std::mem::swap(&mut self.values, &mut self.pending);
        self.pending.clear();
        self.len += self.pending_new;
        self.pending_new = 0;
        self.moves += 1;
        Ok(())
    }

    /// Keeps the cached prefix plus the pending positions `kept` (indices into the new block,
    /// in order): a gather into new tensors.
    pub fn commit_gather(&mut self, kept: &[usize]) -> Result<(), AdapterError> {
        if self.pending.len() != 2 * self.layers {
            return Err(AdapterError::State("commit without a scored pass".into()));
        }
        if kept.iter().any(|&k| k >= self.pending_new) {
            return Err(AdapterError::State(format!(
                "commit names positions {kept:?} of a {}-position pass",
                self.pending_new
            )));
        }
        if kept.len() == self.pending_new && kept.iter().enumerate().all(|(i, &k)| i == k) {
            return self.commit_all();
        }
        let (p, hd, kvh) = (self.len, self.head_dim, self.kv_heads);
        let total = p + self.pending_new;
        let out_len = p + kept.len();
        for i in 0..self.pending.len() {
            let (_, src) = self.pending[i]
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))?;
            if src.len() != kvh * total * hd {
                return Err(AdapterError::State(format!(
                    "KV tensor has {} values, expected {}",
                    src.len(),
                    kvh * total * hd
                )));
            }
            let mut dst = Vec::with_capacity(kvh * out_len * hd);
            for h in 0..kvh {
                let head = &src[h * total * hd..(h + 1) * total * hd];
                dst.extend_from_slice(&head[..p * hd]);
                for &k in kept {
                    dst.extend_from_slice(&head[(p + k) * hd..(p + k + 1) * hd]);
                }
            }
            self.values[i] = Tensor::<f32>::from_array(([1usize, kvh, out_len, hd], dst))
                .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))?
                .into_dyn();
        }
        self.pending.clear();
        self.len = out_len;
        self.pending_new = 0;
        self.gathers += 1;
        Ok(())
    }

    /// Drops every cached position from `len` on (a host copy of the kept prefix).
    pub fn truncate(&mut self, len: usize) -> Result<(), AdapterError> {
        if len >= self.len {
            return Ok(());
        }
        let (p, hd, kvh) = (self.len, self.head_dim, self.kv_heads);
        for i in 0..self.values.len() {
            let (_, src) = self.values[i]
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))?;
            let mut dst = Vec::with_capacity(kvh * len * hd);
            for h in 0..kvh {
                dst.extend_from_slice(&src[h * p * hd..h * p * hd + len * hd]);
            }
            self.values[i] = Tensor::<f32>::from_array(([1usize, kvh, len, hd], dst))
                .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))?
                .into_dyn();
        }
        self.len = len;
        self.gathers += 1;
        Ok(())
    }

    /// A host copy of every cached tensor, `[kv_heads, len, head_dim]` each, in input order.
    pub fn snapshot(&self) -> Result<Vec<Vec<f32>>, AdapterError> {
        self.values
            .iter()
            .map(|v| {
                v.try_extract_tensor::<f32>()
                    .map(|(_, d)| d.to_vec())
                    .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))
            })
            .collect()
    }

    /// Replaces the cache by rows `rows` (in that order) of `src`, a [`KvCache::snapshot`] of
    /// `src_len` positions.
    pub fn load_rows(
        &mut self,
        src: &[Vec<f32>],
        src_len: usize,
        rows: &[usize],
    ) -> Result<(), AdapterError> {
        let (hd, kvh) = (self.head_dim, self.kv_heads);
        if src.len() != 2 * self.layers
            || src.iter().any(|t| t.len() != kvh * src_len * hd)
            || rows.iter().any(|&r| r >= src_len)
        {
            return Err(AdapterError::State(
                "a KV snapshot of another shape cannot be loaded".into(),
            ));
        }
        self.values.clear();
        for t in src {
            let mut dst = Vec::with_capacity(kvh * rows.len() * hd);
            for h in 0..kvh {
                let head = &t[h * src_len * hd..(h + 1) * src_len * hd];
                for &r in rows {
                    dst.extend_from_slice(&head[r * hd..(r + 1) * hd]);
                }
            }
            self.values.push(
                Tensor::<f32>::from_array(([1usize, kvh, rows.len(), hd], dst))
                    .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))?
                    .into_dyn(),
            );
        }
        self.pending.clear();
        self.pending_new = 0;
        self.len = rows.len();
        self.gathers += 1;
        Ok(())
    }

    /// Copies cached rows `first..first + positions.len()` into `dst` (a snapshot of
    /// `dst_len` positions) at `positions`.
    pub fn scatter_rows(
        &self,
        first: usize,
        dst: &mut [Vec<f32>],
        dst_len: usize,
        positions: &[usize],
    ) -> Result<(), AdapterError> {
        let (p, hd, kvh) = (self.len, self.head_dim, self.kv_heads);
        if dst.len() != self.values.len()
            || first + positions.len() > p
            || positions.iter().any(|&q| q >= dst_len)
        {
            return Err(AdapterError::State(
                "KV rows do not fit the snapshot they are copied into".into(),
            ));
        }
        for (v, t) in self.values.iter().zip(dst.iter_mut()) {
            let (_, src) = v
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("KV tensor: {e}")))?;
            if t.len() != kvh * dst_len * hd {
                return Err(AdapterError::State("KV snapshot of another shape".into()));
            }
            for h in 0..kvh {
                for (j, &q) in positions.iter().enumerate() {
                    let s = (h * p + first + j) * hd;
                    let d = (h * dst_len + q) * hd;
                    t[d..d + hd].copy_from_slice(&src[s..s + hd]);
                }
            }
        }
        Ok(())
    }

    /// Gathers (host copies) so far.
    pub fn gathers(&self) -> u64 {
        self.gathers
    }

    /// Zero-copy commits so far.
    pub fn moves(&self) -> u64 {
        self.moves
    }
}

//! Token embeddings from `embed_tokens.onnx`, with a host lookup table for small vocabularies.
//!
//! An embedding lookup is a pure gather, so for vocabularies where `vocab × hidden` fits in
//! [`TABLE_LIMIT`] floats the whole table is computed once at load (one pass over every id) and
//! lookups become copies — no `Session::run` per scored tree or drafted token. Larger models
//! (OpenVLA-7B: 32064 × 4096) keep running the graph.

use std::path::Path;
use std::time::{Duration, Instant};

use ort::value::TensorRef;
use wasd_onnx::manifest::TensorTable;
use wasd_onnx::{Model, RuntimeOptions};

use crate::AdapterError;

/// Largest table kept on the host, in floats (32 MiB).
pub const TABLE_LIMIT: usize = 8 << 20;

/// Embeds token ids.
pub struct Embedder {
    model: Model,
    hidden: usize,
    vocab: usize,
    table: Option<Vec<f32>>,
    ids: Vec<i64>,
    run_time: Duration,
}

impl std::fmt::Debug for Embedder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Embedder")
            .field("path", &self.model.path)
            .field("table", &self.table.is_some())
            .finish()
    }
}

impl Embedder {
    /// Loads `embed_tokens.onnx` for a `vocab × hidden` embedding.
    pub fn load(
        path: &Path,
        spec: Option<&TensorTable>,
        vocab: usize,
        hidden: usize,
        opts: &RuntimeOptions,
    ) -> Result<Self, AdapterError> {
        let model = Model::load(path, "embed_tokens", spec, opts)?;
        let mut e = Embedder {
            model,
            hidden,
            vocab,
            table: None,
            ids: Vec::new(),
            run_time: Duration::ZERO,
        };
        if vocab * hidden <= TABLE_LIMIT {
            let all: Vec<u32> = (0..vocab as u32).collect();
            let mut t = Vec::new();
            e.run(&all, &mut t)?;
            e.table = Some(t);
        }
        Ok(e)
    }

    /// Time spent inside `Session::run` (zero once the table is built).
    pub fn run_time(&self) -> Duration {
        self.run_time
    }

    /// Writes `[ids.len(), hidden]` embeddings into `out` (replacing its contents).
    pub fn embed(&mut self, ids: &[u32], out: &mut Vec<f32>) -> Result<(), AdapterError> {
        out.clear();
        if let Some(bad) = ids.iter().find(|&&t| t as usize >= self.vocab) {
            return Err(AdapterError::Incompatible(format!(
                "token {bad} is outside the embedding's vocabulary ({})",
                self.vocab
            )));
        }
        match &self.table {
            Some(t) => {
                let h = self.hidden;
                for &id in ids {
                    out.extend_from_slice(&t[id as usize * h..(id as usize + 1) * h]);
                }
                Ok(())
            }
            None => self.run(ids, out),
        }
    }

    fn run(&mut self, ids: &[u32], out: &mut Vec<f32>) -> Result<(), AdapterError> {
        self.ids.clear();
        self.ids.extend(ids.iter().map(|&t| t as i64));
        let input = TensorRef::from_array_view(([1usize, ids.len()], self.ids.as_slice()))
            .map_err(|e| AdapterError::Onnx(self.model.run_error(e)))?;
        let file = self.model.path.clone();
        let t0 = Instant::now();
        let outputs = self.model.run(ort::inputs!["input_ids" => input])?;
        self.run_time += t0.elapsed();
        let (shape, data) = outputs["inputs_embeds"]
            .try_extract_tensor::<f32>()
            .map_err(|e| AdapterError::State(format!("inputs_embeds: {e}")))?;
        if data.len() != ids.len() * self.hidden {
            return Err(wasd_onnx::OnnxError::OutputShape {
                file,
                tensor: "inputs_embeds".into(),
                expected: format!("[1, {}, {}]", ids.len(), self.hidden),
                found: shape.to_vec(),
            }
            .into());
        }
        out.clear();
        out.extend_from_slice(data);
        Ok(())
    }
}

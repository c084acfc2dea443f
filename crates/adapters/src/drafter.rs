//! `OnnxDrafter`: an EAGLE-style draft head through ONNX Runtime (contract §6.6).
//!
//! Row `t` of the drafter holds `(target_hidden_t, embed(token_{t+1}))` and predicts token
//! `t + 2`. Each round the drafter first *syncs*: it drops its speculative rows, then appends
//! the rows of the positions the target just committed (their target hidden states, with the
//! embeddings of the tokens after them — ending with the new root). The last synced row's logits
//! give the first draft level; deeper levels feed the drafter's own hidden state forward:
//! a chain of `gamma` tokens, or an EAGLE-2 dynamic tree where every level is one batched pass
//! over the frontier with an ancestor-only attention bias.

use std::path::Path;

use ort::value::TensorRef;
use wasd_onnx::manifest::Manifest;
use wasd_onnx::{Model, RuntimeOptions};
use wasd_spec_loop::{
    BoxError, Candidate, DraftContext, DraftTree, Drafter, Eagle2Config, Eagle2Scratch, NodeId,
    Proposal, ProposalSource, TreeExpander,
};

use crate::embed::Embedder;
use crate::kv::KvCache;
use crate::target::MASKED;
use crate::AdapterError;

/// How the drafter shapes its proposals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DraftMode {
    /// A chain of `gamma` tokens (one pass per token after the first).
    Chain(usize),
    /// An EAGLE-2 dynamic tree.
    Tree(Eagle2Config),
}

/// The EAGLE-style ONNX drafter.
pub struct OnnxDrafter {
    name: String,
    model: Model,
    embed: Embedder,
    hidden: usize,
    vocab: usize,
    cache: KvCache,
    mode: DraftMode,
    prompt_window: Option<usize>,
    committed: usize,
    last_hidden: Vec<f32>,
    last_logits: Vec<f32>,
    // Tree state: hidden output per pool node, speculative rows' pool nodes.
    node_hidden: Vec<f32>,
    spec_nodes: Vec<NodeId>,
    scratch: Eagle2Scratch,
    bias: Vec<f32>,
    positions: Vec<i64>,
    out_logits: Vec<f32>,
    out_hidden: Vec<f32>,
    passes: u32,
}

impl std::fmt::Debug for OnnxDrafter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxDrafter")
            .field("name", &self.name)
            .finish()
    }
}

impl OnnxDrafter {
    /// Loads a drafter directory; `target_dir` provides `embed_tokens.onnx` (the drafter reads
    /// the target's embeddings). The drafter's `target` name must match the target manifest's.
    pub fn load(
        dir: &Path,
        target_dir: &Path,
        mode: DraftMode,
        opts: &RuntimeOptions,
    ) -> Result<Self, AdapterError> {
        let m = Manifest::load(dir)?;
        if m.kind != "drafter" {
            return Err(m
                .error(format!("kind is `{}`, expected `drafter`", m.kind))
                .into());
        }
        let t = Manifest::load(target_dir)?;
        if let Some(want) = &m.target {
            if want != &t.name {
                return Err(AdapterError::Incompatible(format!(
                    "drafter `{}` was distilled from `{want}`, but the target is `{}`",
                    m.name, t.name
                )));
            }
        }
        let dec = m.section(&m.decoder, "decoder")?;
        let vocab = m.vocab_size.unwrap_or(dec.vocab_size);
        let target_vocab = t.section(&t.decoder, "decoder")?.vocab_size;
        if vocab != target_vocab {
            return Err(AdapterError::Incompatible(format!(
                "drafter vocabulary has {vocab} entries, target {target_vocab}"
            )));
        }
        if let (Some(da), Some(ta)) = (&m.action, &t.action) {
            if da.vocab_base != ta.vocab_base || da.bins != ta.bins || da.dims != ta.dims {
                return Err(AdapterError::Incompatible(format!(
                    "drafter action tokens (base {:?}, {:?} bins, {} dims) differ from the \
                     target's (base {:?}, {:?} bins, {} dims)",
                    da.vocab_base, da.bins, da.dims, ta.vocab_base, ta.bins, ta.dims
                )));
            }
        }
        if m.hidden_size != t.hidden_size {
            return Err(AdapterError::Incompatible(format!(
                "drafter hidden size {} but target hidden size {}",
                m.hidden_size, t.hidden_size
            )));
        }
        let model = Model::load(
            &m.require_file("drafter")?,
            "drafter",
            m.tensors_of("drafter"),
            opts,
        )?;
        let embed = Embedder::load(
            &t.require_file("embed_tokens")?,
            t.tensors_of("embed_tokens"),
            target_vocab,
            t.hidden_size,
            opts,
        )?;
        if m.prompt_window == Some(0) {
            return Err(m
                .error("`prompt_window` must be at least 1 (or absent: the whole prompt)")
                .into());
        }
        let cache = KvCache::new(dec.num_layers, dec.num_kv_heads, dec.head_dim)?;
        Ok(OnnxDrafter {
            name: m.name.clone(),
            model,
            embed,
            hidden: m.hidden_size,
            vocab,
            cache,
            mode,
            prompt_window: m.prompt_window,
            committed: 0,
            last_hidden: Vec::new(),
            last_logits: Vec::new(),
            node_hidden: Vec::new(),
            spec_nodes: Vec::new(),
            scratch: Eagle2Scratch::default(),
            bias: Vec::new(),
            positions: Vec::new(),
            out_logits: Vec::new(),
            out_hidden: Vec::new(),
            passes: 0,
        })
    }

    /// The drafting mode.
    pub fn mode(&self) -> DraftMode {
        self.mode
    }

    /// How many of the prompt's last rows the drafter's prefill covers (`None`: all of them).
    pub fn prompt_window(&self) -> Option<usize> {
        self.prompt_window
    }

    fn embed_ids(&mut self, ids: &[u32]) -> Result<Vec<f32>, AdapterError> {
        let mut out = Vec::with_capacity(ids.len() * self.hidden);
        self.embed.embed(ids, &mut out)?;
        Ok(out)
    }

    /// One drafter pass over `t` rows (bias and positions already set); outputs in
    /// `out_logits` / `out_hidden`, cache rows appended.
    fn run(&mut self, embeds: &[f32], target_hidden: &[f32], t: usize) -> Result<(), AdapterError> {
        let h = self.hidden;
        let p = self.cache.len();
        let e = |m: &Model, e: ort::Error| AdapterError::Onnx(m.run_error(e));
        let emb =
            TensorRef::from_array_view(([1usize, t, h], embeds)).map_err(|x| e(&self.model, x))?;
        let th = TensorRef::from_array_view(([1usize, t, h], target_hidden))
            .map_err(|x| e(&self.model, x))?;
        let bias = TensorRef::from_array_view(([1usize, 1, t, p + t], self.bias.as_slice()))
            .map_err(|x| e(&self.model, x))?;
        let pos = TensorRef::from_array_view(([1usize, t], self.positions.as_slice()))
            .map_err(|x| e(&self.model, x))?;
        let mut inputs: Vec<(
            std::borrow::Cow<'_, str>,
            ort::session::SessionInputValue<'_>,
        )> = vec![
            ("inputs_embeds".into(), emb.into()),
            ("target_hidden".into(), th.into()),
            ("attention_bias".into(), bias.into()),
            ("position_ids".into(), pos.into()),
        ];
        for (name, v) in self.cache.input_names.iter().zip(self.cache.values()) {
            inputs.push((name.as_str().into(), v.into()));
        }
        let file = self.model.path.clone();
        let mut out = self.model.run(inputs)?;
        self.passes += 1;
        {
            let (_, l) = out["logits"]
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("drafter logits: {e}")))?;
            let (_, hs) = out["hidden_states"]
                .try_extract_tensor::<f32>()
                .map_err(|e| AdapterError::State(format!("drafter hidden_states: {e}")))?;
            if l.len() != t * self.vocab || hs.len() != t * h {
                return Err(wasd_onnx::OnnxError::OutputShape {
                    file,
                    tensor: "logits/hidden_states".into(),
                    expected: format!("[1, {t}, {}] / [1, {t}, {h}]", self.vocab),
                    found: vec![l.len() as i64, hs.len() as i64],
                }
                .into());
            }
            self.out_logits.clear();
            self.out_logits.extend_from_slice(l);
            self.out_hidden.clear();
            self.out_hidden.extend_from_slice(hs);
        }
        self.cache.take_pending(&mut out, t)?;
        drop(out);
        self.cache.commit_all()
    }

    fn causal_bias(&mut self, t: usize) {
        let p = self.cache.len();
        self.bias.clear();
        self.bias.resize(t * (p + t), 0.0);
        for q in 0..t {
            for k in q + 1..t {
                self.bias[q * (p + t) + p + k] = MASKED;
            }
        }
        self.positions.clear();
        self.positions.extend((p..p + t).map(|x| x as i64));
    }

    /// Appends the rows of the positions the target committed since the last round.
    fn sync(&mut self, ctx: &DraftContext<'_>) -> Result<(), AdapterError> {
        let rows = ctx.hidden.ok_or_else(|| {
            AdapterError::Incompatible(
                "the EAGLE drafter needs the target's hidden states (decoder.hidden_states)".into(),
            )
        })?;
        let h = self.hidden;
        if rows.width != h {
            return Err(AdapterError::Incompatible(format!(
                "target hidden width {} but drafter width {h}",
                rows.width
            )));
        }
        let mut n = rows.rows();
        let (embeds, hidden): (Vec<f32>, &[f32]) = if ctx.round == 0 {
            // Prefill: shifted input embeddings, then the root's embedding; a drafter with a
            // prompt window takes the last `k` of those rows only (RoPE sees relative positions,
            // so they start at position 0 as in training).
            self.cache.reset()?;
            let inp = rows.input_embeds.ok_or_else(|| {
                AdapterError::Incompatible("the target kept no prefill input embeddings".into())
            })?;
            let skip = n - self.prompt_window.unwrap_or(n).min(n);
            let mut e = Vec::with_capacity((n - skip) * h);
            e.extend_from_slice(&inp[(1 + skip) * h..n * h]);
            e.extend(self.embed_ids(&[ctx.root])?);
            n -= skip;
            (e, &rows.hidden[skip * h..])
        } else {
            self.cache.truncate(self.committed)?;
            // Tokens after the committed rows: the last `n` decided tokens (ending at the root).
            if ctx.committed.len() < n {
                return Err(AdapterError::State(format!(
                    "{n} new target rows but only {} decided tokens",
                    ctx.committed.len()
                )));
            }
            let after = ctx.committed[ctx.committed.len() - n..].to_vec();
            (self.embed_ids(&after)?, rows.hidden)
        };
        self.causal_bias(n);
        self.run(&embeds, hidden, n)?;
        self.committed = self.cache.len();
        self.last_hidden.clear();
        self.last_hidden
            .extend_from_slice(&self.out_hidden[(n - 1) * h..n * h]);
        self.last_logits.clear();
        let v = self.vocab;
        self.last_logits
            .extend_from_slice(&self.out_logits[(n - 1) * v..n * v]);
        Ok(())
    }

    fn draft_chain(&mut self, gamma: usize, out: &mut Proposal) -> Result<(), AdapterError> {
        let h = self.hidden;
        let v = self.vocab;
        let mut logits = self.last_logits.clone();
        let mut prev_hidden = self.last_hidden.clone();
        for s in 0..gamma {
            let tok =
                wasd_spec_loop::argmax(&logits, s).map_err(|source| AdapterError::Logits {
                    file: self.model.path.clone(),
                    source,
                })?;
            out.tree.extend_chain(&[tok]);
            if s + 1 == gamma {
                break;
            }
            let e = self.embed_ids(&[tok])?;
            self.causal_bias(1);
            self.run(&e, &prev_hidden, 1)?;
            logits.clear();
            logits.extend_from_slice(&self.out_logits[..v]);
            prev_hidden.clear();
            prev_hidden.extend_from_slice(&self.out_hidden[..h]);
        }
        Ok(())
    }
}

/// Top-k `(token, log-softmax)` of a row, best first (ties to the lower id).
fn top_k(row: &[f32], k: usize, out: &mut Vec<Candidate>) -> Result<(), String> {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if !max.is_finite() || row.iter().any(|x| x.is_nan()) {
        return Err("drafter logits are not finite".into());
    }
    let lse = max + row.iter().map(|&x| (x - max).exp()).sum::<f32>().ln();
    let mut idx: Vec<u32> = (0..row.len() as u32).collect();
    let by = |a: &u32, b: &u32| {
        row[*b as usize]
            .partial_cmp(&row[*a as usize])
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.cmp(b))
    };
    let k = k.min(row.len());
    if k < idx.len() {
        idx.select_nth_unstable_by(k - 1, by);
        idx.truncate(k);
    }
    idx.sort_unstable_by(by);
    out.extend(idx.into_iter().map(|i| Candidate {
        token: i,
        logp: row[i as usize] - lse,
    }));
    Ok(())
}

struct Expander<'a> {
    d: &'a mut OnnxDrafter,
}

impl TreeExpander for Expander<'_> {
    fn expand(
        &mut self,
        pool: &DraftTree,
        frontier: &[NodeId],
        k: usize,
        out: &mut Vec<Candidate>,
    ) -> Result<(), BoxError> {
        let d = &mut *self.d;
        let h = d.hidden;
        let v = d.vocab;
        if frontier == [0] {
            // Root children come from the last synced row.
            d.node_hidden.clear();
            d.node_hidden.resize(h, 0.0);
            d.node_hidden[..h].copy_from_slice(&d.last_hidden);
            d.spec_nodes.clear();
            return top_k(&d.last_logits, k, out).map_err(Into::into);
        }
        // Hidden outputs of every pool node get stored as nodes are expanded; parents of this
        // frontier were expanded in the previous level (or are the root).
        let toks: Vec<u32> = frontier.iter().map(|&n| pool.token(n)).collect();
        let embeds = d.embed_ids(&toks)?;
        let mut th = Vec::with_capacity(frontier.len() * h);
        for &n in frontier {
            let p = pool.parent(n).unwrap_or(0);
            let row = d.row_of(p);
            th.extend_from_slice(&d.node_hidden[row * h..(row + 1) * h]);
        }
        // Bias: committed rows visible; speculative rows only if they are ancestors; self.
        let p_len = d.cache.len();
        let t = frontier.len();
        d.bias.clear();
        d.bias.resize(t * (p_len + t), 0.0);
        for (q, &n) in frontier.iter().enumerate() {
            let row = &mut d.bias[q * (p_len + t)..(q + 1) * (p_len + t)];
            for (j, &sn) in d.spec_nodes.iter().enumerate() {
                if !pool.is_ancestor_or_self(sn, n) {
                    row[d.committed + j] = MASKED;
                }
            }
            for j in 0..t {
                if j != q {
                    row[p_len + j] = MASKED;
                }
            }
        }
        d.positions.clear();
        d.positions.extend(
            frontier
                .iter()
                .map(|&n| (d.committed + pool.depth(n) - 1) as i64),
        );
        d.run(&embeds, &th, t)?;
        for (q, &n) in frontier.iter().enumerate() {
            d.spec_nodes.push(n);
            d.node_hidden
                .extend_from_slice(&d.out_hidden[q * h..(q + 1) * h]);
            top_k(&d.out_logits[q * v..(q + 1) * v], k, out)?;
        }
        Ok(())
    }
}

impl OnnxDrafter {
    /// Index into `node_hidden` of a pool node (root = 0; others by expansion order).
    fn row_of(&self, node: NodeId) -> usize {
        if node == 0 {
            0
        } else {
            1 + self
                .spec_nodes
                .iter()
                .position(|&n| n == node)
                .expect("parents are expanded before their children")
        }
    }
}

impl Drafter for OnnxDrafter {
    fn propose(&mut self, ctx: &DraftContext<'_>, out: &mut Proposal) -> Result<(), BoxError> {
        self.passes = 0;
        self.sync(ctx)?;
        out.source = ProposalSource::Drafter;
        match self.mode {
            DraftMode::Chain(gamma) => self.draft_chain(gamma.min(ctx.max_depth), out)?,
            DraftMode::Tree(cfg) => {
                let mut scratch = std::mem::take(&mut self.scratch);
                let mut tree = std::mem::replace(&mut out.tree, DraftTree::new(ctx.root));
                let r = cfg.build(
                    ctx.root,
                    ctx.max_depth,
                    &mut Expander { d: self },
                    &mut scratch,
                    &mut tree,
                );
                out.tree = tree;
                self.scratch = scratch;
                r?;
            }
        }
        out.passes = self.passes;
        Ok(())
    }

    fn proposes_trees(&self) -> bool {
        matches!(self.mode, DraftMode::Tree(_))
    }

    fn vocab_size(&self) -> Option<usize> {
        Some(self.vocab)
    }
}

//! HeiSD's retrieval store: key vector → action tokens (+ look-ahead tokens, + the stored
//! lm_head-input feature used by verify-skip), with exact top-K cosine lookup, optionally
//! within one named collection (HeiSD keeps one collection per task and queries the known task's).
//!
//! # File format (`.wret`, little-endian; version 1, or 2 when the store has collections)
//!
//! ```text
//! offset  size  field
//! 0       8     magic  b"WASDRET1"
//! 8       4     u32 version (1 or 2)
//! 12      4     u32 key_dim            (> 0)
//! 16      4     u32 tokens_per_action  (> 0; 7 for OpenVLA)
//! 20      4     u32 lookahead          (look-ahead actions per entry; HeiSD stores 3)
//! 24      4     u32 feature_dim        (0 = no verify-skip features)
//! 28      8     u64 entries
//! version 2 only:
//! 36      4     u32 collections        (> 0)
//!         …     per collection: u32 byte length, UTF-8 name (e.g. the task instruction)
//! then the entries, each:
//!                 u32 collection index  (version 2 only; < collections)
//!                 f32 key[key_dim]
//!                 u32 tokens[tokens_per_action * (1 + lookahead)]   current action first
//!                 f32 feature[feature_dim]
//! ```
//!
//! Keys are L2-normalized when loaded (a zero or non-finite key is an error), so lookup is a
//! dot product. LIBERO demonstrations (HDF5) are converted into this format by
//! `python -m wasd_train.retrieval_store`, which names one collection per task file after its
//! instruction; [`RetrievalStore::collection_index`] finds a collection by name (ASCII case and
//! surrounding whitespace ignored).
//!
//! Lookup is exact (a linear scan with an 8-lane dot product, over one collection's entries when
//! one is named); see `benches/retrieval.rs` for the latency at 10k and 100k entries. No ANN index
//! is used.

use std::io::{Read, Write};
use std::path::Path;

/// File magic.
pub const MAGIC: &[u8; 8] = b"WASDRET1";
/// File format version of stores without collections.
pub const VERSION: u32 = 1;
/// File format version of stores with named collections.
pub const VERSION_COLLECTIONS: u32 = 2;
/// Longest collection name a file may hold, in bytes.
pub const MAX_COLLECTION_NAME: usize = 4096;

/// Errors of building, reading or querying a store.
#[derive(Debug, thiserror::Error)]
pub enum RetrievalError {
    /// Reading or writing failed.
    #[error("retrieval store I/O: {0}")]
    Io(#[from] std::io::Error),
    /// The file does not start with the magic.
    #[error("not a wasd retrieval store (bad magic)")]
    BadMagic,
    /// Unknown version.
    #[error(
        "unsupported retrieval store version {0} (expected {VERSION} or {VERSION_COLLECTIONS})"
    )]
    UnsupportedVersion(u32),
    /// A vector or token list has the wrong length.
    #[error("{what} has {got} values, expected {expected}")]
    Dimension {
        /// What was wrong.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// A key cannot be normalized.
    #[error("entry {index}: key is zero or not finite")]
    BadKey {
        /// Entry index.
        index: usize,
    },
    /// A header value is invalid.
    #[error("invalid store header: {0}")]
    BadHeader(String),
    /// A collection is missing, unknown or named twice.
    #[error("retrieval store collections: {0}")]
    Collection(String),
}

/// One stored demonstration point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetrievalEntry<'a> {
    /// The normalized key.
    pub key: &'a [f32],
    /// The action's tokens.
    pub tokens: &'a [u32],
    /// Look-ahead actions' tokens, `lookahead * tokens_per_action`.
    pub lookahead: &'a [u32],
    /// The stored lm_head-input feature, when the store has features.
    pub feature: Option<&'a [f32]>,
}

/// A lookup result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Entry index.
    pub index: usize,
    /// Cosine similarity to the query.
    pub similarity: f32,
}

/// The store (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct RetrievalStore {
    key_dim: usize,
    tokens_per_action: usize,
    lookahead: usize,
    feature_dim: usize,
    keys: Vec<f32>,
    tokens: Vec<u32>,
    features: Vec<f32>,
    /// Collection names (empty: the store has no collections).
    collections: Vec<String>,
    /// Per collection, its entries in insertion order.
    members: Vec<Vec<u32>>,
    /// Per entry, its collection (empty when the store has no collections).
    collection_of: Vec<u32>,
}

impl RetrievalStore {
    /// An empty store.
    pub fn new(
        key_dim: usize,
        tokens_per_action: usize,
        lookahead: usize,
        feature_dim: usize,
    ) -> Result<Self, RetrievalError> {
        if key_dim == 0 || tokens_per_action == 0 {
            return Err(RetrievalError::BadHeader(format!(
                "key_dim ({key_dim}) and tokens_per_action ({tokens_per_action}) must be > 0"
            )));
        }
        Ok(RetrievalStore {
            key_dim,
            tokens_per_action,
            lookahead,
            feature_dim,
            keys: Vec::new(),
            tokens: Vec::new(),
            features: Vec::new(),
            collections: Vec::new(),
            members: Vec::new(),
            collection_of: Vec::new(),
        })
    }

    /// Adds a named collection (e.g. one task) and returns its index. Collections must be added
    /// before any entry; names must be unique under [`RetrievalStore::collection_index`]'s
    /// matching and at most [`MAX_COLLECTION_NAME`] bytes.
    pub fn add_collection(&mut self, name: &str) -> Result<usize, RetrievalError> {
        if !self.is_empty() {
            return Err(RetrievalError::Collection(
                "collections must be added before the entries".into(),
            ));
        }
        if name.len() > MAX_COLLECTION_NAME {
            return Err(RetrievalError::Collection(format!(
                "a name of {} bytes (at most {MAX_COLLECTION_NAME})",
                name.len()
            )));
        }
        if let Some(i) = self.collection_index(name) {
            return Err(RetrievalError::Collection(format!(
                "{name:?} is the same name as collection {i} ({:?})",
                self.collections[i]
            )));
        }
        self.collections.push(name.to_string());
        self.members.push(Vec::new());
        Ok(self.collections.len() - 1)
    }

    /// Collection names, in index order (empty when the store has none).
    pub fn collections(&self) -> &[String] {
        &self.collections
    }

    /// The collection named `name`, comparing with ASCII case and surrounding whitespace
    /// ignored (an instruction typed with a capital or a trailing newline still finds its task).
    pub fn collection_index(&self, name: &str) -> Option<usize> {
        let want = name.trim();
        self.collections
            .iter()
            .position(|c| c.trim().eq_ignore_ascii_case(want))
    }

    /// Entry `i`'s collection (`None` when the store has no collections or `i` is out of range).
    pub fn collection_of(&self, i: usize) -> Option<usize> {
        self.collection_of.get(i).map(|&c| c as usize)
    }

    /// Entries in collection `c` (0 for an unknown index).
    pub fn collection_len(&self, c: usize) -> usize {
        self.members.get(c).map_or(0, Vec::len)
    }

    /// Key dimension.
    pub fn key_dim(&self) -> usize {
        self.key_dim
    }

    /// Tokens per action.
    pub fn tokens_per_action(&self) -> usize {
        self.tokens_per_action
    }

    /// Look-ahead actions per entry.
    pub fn lookahead(&self) -> usize {
        self.lookahead
    }

    /// Feature dimension (0 = none).
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    /// Entries.
    pub fn len(&self) -> usize {
        self.keys.len() / self.key_dim
    }

    /// No entries?
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    fn stride(&self) -> usize {
        self.tokens_per_action * (1 + self.lookahead)
    }

    /// Adds an entry to a store without collections; the key is normalized. `lookahead` must
    /// hold `lookahead * tokens_per_action` tokens; `feature` is required exactly when
    /// `feature_dim > 0`.
    pub fn push(
        &mut self,
        key: &[f32],
        tokens: &[u32],
        lookahead: &[u32],
        feature: Option<&[f32]>,
    ) -> Result<(), RetrievalError> {
        self.push_entry(None, key, tokens, lookahead, feature)
    }

    /// Adds an entry to collection `collection` (see [`RetrievalStore::push`]).
    pub fn push_to(
        &mut self,
        collection: usize,
        key: &[f32],
        tokens: &[u32],
        lookahead: &[u32],
        feature: Option<&[f32]>,
    ) -> Result<(), RetrievalError> {
        self.push_entry(Some(collection), key, tokens, lookahead, feature)
    }

    fn push_entry(
        &mut self,
        collection: Option<usize>,
        key: &[f32],
        tokens: &[u32],
        lookahead: &[u32],
        feature: Option<&[f32]>,
    ) -> Result<(), RetrievalError> {
        match (collection, self.collections.len()) {
            (None, 0) => {}
            (None, n) => {
                return Err(RetrievalError::Collection(format!(
                    "entry {} names no collection; the store has {n}",
                    self.len()
                )))
            }
            (Some(c), n) if c >= n => {
                return Err(RetrievalError::Collection(format!(
                    "entry {} names collection {c}; the store has {n}",
                    self.len()
                )))
            }
            (Some(_), _) => {}
        }
        let dim = |what, expected: usize, got: usize| {
            if expected == got {
                Ok(())
            } else {
                Err(RetrievalError::Dimension {
                    what,
                    expected,
                    got,
                })
            }
        };
        dim("key", self.key_dim, key.len())?;
        dim("tokens", self.tokens_per_action, tokens.len())?;
        dim(
            "look-ahead tokens",
            self.lookahead * self.tokens_per_action,
            lookahead.len(),
        )?;
        let f = feature.unwrap_or(&[]);
        dim("feature", self.feature_dim, f.len())?;
        let norm = l2(key);
        if !(norm.is_finite() && norm > 0.0) {
            return Err(RetrievalError::BadKey { index: self.len() });
        }
        // Every check passed: record the collection (`len()` is still this entry's index).
        if let Some(c) = collection {
            let index = self.len() as u32;
            self.members[c].push(index);
            self.collection_of.push(c as u32);
        }
        // Already unit keys (e.g. read back from a file) are kept bit for bit.
        if (norm - 1.0).abs() <= 1e-6 {
            self.keys.extend_from_slice(key);
        } else {
            self.keys.extend(key.iter().map(|x| x / norm));
        }
        self.tokens.extend_from_slice(tokens);
        self.tokens.extend_from_slice(lookahead);
        self.features.extend_from_slice(f);
        Ok(())
    }

    /// Entry `i`.
    pub fn entry(&self, i: usize) -> Option<RetrievalEntry<'_>> {
        if i >= self.len() {
            return None;
        }
        let s = self.stride();
        let toks = &self.tokens[i * s..(i + 1) * s];
        Some(RetrievalEntry {
            key: &self.keys[i * self.key_dim..(i + 1) * self.key_dim],
            tokens: &toks[..self.tokens_per_action],
            lookahead: &toks[self.tokens_per_action..],
            feature: (self.feature_dim > 0)
                .then(|| &self.features[i * self.feature_dim..(i + 1) * self.feature_dim]),
        })
    }

    /// The `k` entries most cosine-similar to `query`, best first (lower index on ties), into
    /// `out`. A zero query gives similarity 0 for every entry.
    pub fn top_k(&self, query: &[f32], k: usize, out: &mut Vec<Hit>) -> Result<(), RetrievalError> {
        self.top_k_in(query, k, None, out)
    }

    /// [`RetrievalStore::top_k`] over the entries of collection `collection` only (`None`: all
    /// entries). An index the store does not have is an error.
    pub fn top_k_in(
        &self,
        query: &[f32],
        k: usize,
        collection: Option<usize>,
        out: &mut Vec<Hit>,
    ) -> Result<(), RetrievalError> {
        out.clear();
        if query.len() != self.key_dim {
            return Err(RetrievalError::Dimension {
                what: "query",
                expected: self.key_dim,
                got: query.len(),
            });
        }
        if let Some(c) = collection {
            if c >= self.collections.len() {
                return Err(RetrievalError::Collection(format!(
                    "query names collection {c}; the store has {}",
                    self.collections.len()
                )));
            }
        }
        if k == 0 || self.is_empty() {
            return Ok(());
        }
        let norm = l2(query);
        let inv = if norm.is_finite() && norm > 0.0 {
            1.0 / norm
        } else {
            0.0
        };
        let mut worst = f32::NEG_INFINITY;
        let mut visit = |i: usize| {
            let key = &self.keys[i * self.key_dim..(i + 1) * self.key_dim];
            let s = dot(key, query) * inv;
            let s = if s.is_nan() { f32::NEG_INFINITY } else { s };
            if out.len() == k && s <= worst {
                return;
            }
            let at = out.partition_point(|h| h.similarity >= s);
            out.insert(
                at,
                Hit {
                    index: i,
                    similarity: s,
                },
            );
            out.truncate(k);
            worst = out.last().map_or(f32::NEG_INFINITY, |h| h.similarity);
        };
        match collection {
            // members are in increasing index order, so ties still go to the lower index
            Some(c) => self.members[c].iter().for_each(|&i| visit(i as usize)),
            None => (0..self.len()).for_each(visit),
        }
        Ok(())
    }

    /// Writes the store in the documented format.
    pub fn write_to(&self, mut w: impl Write) -> Result<(), RetrievalError> {
        w.write_all(MAGIC)?;
        let version = if self.collections.is_empty() {
            VERSION
        } else {
            VERSION_COLLECTIONS
        };
        for v in [
            version,
            self.key_dim as u32,
            self.tokens_per_action as u32,
            self.lookahead as u32,
            self.feature_dim as u32,
        ] {
            w.write_all(&v.to_le_bytes())?;
        }
        w.write_all(&(self.len() as u64).to_le_bytes())?;
        if !self.collections.is_empty() {
            w.write_all(&(self.collections.len() as u32).to_le_bytes())?;
            for name in &self.collections {
                w.write_all(&(name.len() as u32).to_le_bytes())?;
                w.write_all(name.as_bytes())?;
            }
        }
        let s = self.stride();
        let mut buf = Vec::new();
        for i in 0..self.len() {
            buf.clear();
            if let Some(&c) = self.collection_of.get(i) {
                buf.extend_from_slice(&c.to_le_bytes());
            }
            for x in &self.keys[i * self.key_dim..(i + 1) * self.key_dim] {
                buf.extend_from_slice(&x.to_le_bytes());
            }
            for t in &self.tokens[i * s..(i + 1) * s] {
                buf.extend_from_slice(&t.to_le_bytes());
            }
            for x in &self.features[i * self.feature_dim..(i + 1) * self.feature_dim] {
                buf.extend_from_slice(&x.to_le_bytes());
            }
            w.write_all(&buf)?;
        }
        Ok(w.flush()?)
    }

    /// Reads a store in the documented format.
    pub fn read_from(mut r: impl Read) -> Result<Self, RetrievalError> {
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)?;
        if &magic != MAGIC {
            return Err(RetrievalError::BadMagic);
        }
        let mut u32s = [0u32; 5];
        for v in &mut u32s {
            let mut b = [0u8; 4];
            r.read_exact(&mut b)?;
            *v = u32::from_le_bytes(b);
        }
        let [version, key_dim, tpa, lookahead, feature_dim] = u32s.map(|v| v as usize);
        let version = version as u32;
        if version != VERSION && version != VERSION_COLLECTIONS {
            return Err(RetrievalError::UnsupportedVersion(version));
        }
        let mut b = [0u8; 8];
        r.read_exact(&mut b)?;
        let n = u64::from_le_bytes(b);
        let mut store = RetrievalStore::new(key_dim, tpa, lookahead, feature_dim)?;
        let read_u32 = |r: &mut dyn Read| -> Result<u32, RetrievalError> {
            let mut b = [0u8; 4];
            r.read_exact(&mut b)?;
            Ok(u32::from_le_bytes(b))
        };
        let has_collections = version == VERSION_COLLECTIONS;
        if has_collections {
            let count = read_u32(&mut r)?;
            if count == 0 {
                return Err(RetrievalError::BadHeader(
                    "a version-2 store with no collections".into(),
                ));
            }
            for c in 0..count {
                let len = read_u32(&mut r)? as usize;
                if len > MAX_COLLECTION_NAME {
                    return Err(RetrievalError::BadHeader(format!(
                        "collection {c}: a name of {len} bytes (at most {MAX_COLLECTION_NAME})"
                    )));
                }
                let mut name = vec![0u8; len];
                r.read_exact(&mut name)?;
                let name = String::from_utf8(name).map_err(|_| {
                    RetrievalError::BadHeader(format!("collection {c}: the name is not UTF-8"))
                })?;
                store.add_collection(&name)?;
            }
        }
        let ntok = tpa * (1 + lookahead);
        let entry_bytes = 4 * (usize::from(has_collections) + key_dim + ntok + feature_dim);
        let mut buf = vec![0u8; entry_bytes];
        let (mut key, mut toks, mut feat) = (
            Vec::with_capacity(key_dim),
            Vec::with_capacity(ntok),
            Vec::with_capacity(feature_dim),
        );
        for _ in 0..n {
            r.read_exact(&mut buf)?;
            let mut words = buf.chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]);
            let collection =
                has_collections.then(|| words.next().map(u32::from_le_bytes).unwrap_or(0) as usize);
            key.clear();
            key.extend(words.by_ref().take(key_dim).map(f32::from_le_bytes));
            toks.clear();
            toks.extend(words.by_ref().take(ntok).map(u32::from_le_bytes));
            feat.clear();
            feat.extend(words.map(f32::from_le_bytes));
            store.push_entry(
                collection,
                &key,
                &toks[..tpa],
                &toks[tpa..],
                (feature_dim > 0).then_some(feat.as_slice()),
            )?;
        }
        Ok(store)
    }

    /// Reads a store file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, RetrievalError> {
        let f = std::fs::File::open(path)?;
        Self::read_from(std::io::BufReader::new(f))
    }

    /// Writes a store file.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), RetrievalError> {
        let f = std::fs::File::create(path)?;
        self.write_to(std::io::BufWriter::new(f))
    }
}

/// Euclidean norm.
pub fn l2(v: &[f32]) -> f32 {
    dot(v, v).sqrt()
}

/// Cosine similarity (0 when either vector is zero or the lengths differ).
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return 0.0;
    }
    let d = l2(a) * l2(b);
    if d > 0.0 && d.is_finite() {
        dot(a, b) / d
    } else {
        0.0
    }
}

/// Dot product with 8 independent accumulators (auto-vectorizes).
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

//! The TOML config that assembles a policy: target, world bias, drafter, verifier.
//!
//! ```toml
//! [target]
//! dir = "../fixtures/tiny"      # relative to this file
//! unnorm_key = "libero_object"  # optional; the manifest's default otherwise
//! intra_threads = 1
//!
//! [world_bias]
//! kind = "onnx"                 # none | onnx (fused world_bias.onnx) | onnx-split
//!
//! [drafter]
//! kind = "eagle"                # none (autoregressive) | eagle
//! dir = "../fixtures/tiny/drafter"
//! shape = "tree"                # chain | tree | auto
//! gamma = 4                     # chain length (auto: the longest chain considered)
//! calibration = 20              # auto: calibration actions (default 4 x (gamma + 1))
//! total_tokens = 50             # tree: nodes incl. root
//! depth = 4                     # tree: expansion rounds (deepest draft = depth + 1)
//! top_k = 8
//! prefill_draft = "none"        # none | previous-action (scored in the prefill pass)
//! prefill_draft_rho = 0         # its acceptance tolerance in bins (0: exact, lossless)
//!
//! [verifier]
//! kind = "rho"                  # exact | rho | kerv | heisd
//! rho = 10
//! # [verifier.kerv] / [verifier.heisd]: every KERV / HeiSD parameter (wasd_verifiers::KervConfig,
//! # HeiSdConfig; omitted keys take the spec's defaults)
//!
//! # HeiSD drafting: kind = "retrieval" (store only) or "hybrid" (store + eagle drafter):
//! # [drafter] store = "path/to/store.wret"; [drafter.retrieval] / [drafter.hybrid] tables;
//! # [drafter.retrieval] scope = "task" queries only the collection named like the instruction
//!
//! [runtime]                     # optional: ONNX Runtime session options and the schedule
//! optimization = "all"          # disable | basic | extended | layout | all (graph rewrites)
//! memory_pattern = true         # ONNX Runtime's memory-pattern planning
//! cpu_arena = true              # ONNX Runtime's CPU arena allocator
//! prepacking = true             # MatMul weight pre-packing
//! spinning = true               # intra-op threads spin while idle (intra_threads > 1 only)
//! concurrent_world_bias = false # world bias on a second thread beside the vision encoder
//!
//! [server]                      # optional: `wasd serve` settings (see wasd-server)
//! workers = 2
//! ```
//!
//! Unknown keys are errors, so a typo never silently falls back to a default.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use wasd_spec_loop::{Drafter, Policy, TargetModel, Verifier, WorldBias};

use crate::{AdapterError, OnnxTarget};

mod build;

/// `[target]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetConfig {
    /// Model directory (relative paths are relative to the config file).
    pub dir: PathBuf,
    /// Un-normalization statistics key.
    #[serde(default)]
    pub unnorm_key: Option<String>,
    /// ONNX Runtime intra-op threads per session.
    #[serde(default = "one")]
    pub intra_threads: usize,
    /// `[target.prefill_reuse]`: reuse the previous frame's prefill rows of unchanged patches
    /// (opt-in, lossy; the policy then keeps episode state).
    #[serde(default)]
    pub prefill_reuse: Option<crate::PrefillReuseConfig>,
}

fn one() -> usize {
    1
}

/// `[world_bias]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldBiasConfig {
    /// `none`, `onnx` or `onnx-split`.
    #[serde(default = "none")]
    pub kind: String,
    /// Directory holding the WAB files (default: the target's).
    #[serde(default)]
    pub dir: Option<PathBuf>,
}

impl Default for WorldBiasConfig {
    fn default() -> Self {
        WorldBiasConfig {
            kind: none(),
            dir: None,
        }
    }
}

fn none() -> String {
    "none".into()
}

/// `[drafter]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DrafterConfig {
    /// `none` or `eagle`.
    #[serde(default = "none")]
    pub kind: String,
    /// Drafter directory.
    #[serde(default)]
    pub dir: Option<PathBuf>,
    /// `chain`, `tree` or `auto`: a chain whose length is chosen per round from the costs and
    /// acceptance measured while the policy runs (`wasd_spec_loop::shape`), up to `gamma`,
    /// falling back to plain AR where no chain pays. With a lossless verifier (`exact`) the
    /// choice never changes the actions and is revised before every action. With a relaxed
    /// one (`rho`) it changes them, so it is made once, after `calibration` actions decoded on
    /// a fixed schedule, and frozen: from then on the policy is deterministic, but the frozen
    /// choice rests on measured times and may differ between machines or runs (use `chain`
    /// with a fixed `gamma` where that matters).
    #[serde(default = "tree")]
    pub shape: String,
    /// Chain length.
    #[serde(default = "four")]
    pub gamma: usize,
    /// `auto`: actions decoded on the fixed calibration schedule (chain lengths cycling through
    /// `0..=gamma`) before the shape is chosen; default `4 * (gamma + 1)`.
    #[serde(default)]
    pub calibration: Option<usize>,
    /// Tree nodes, root included.
    #[serde(default = "fifty")]
    pub total_tokens: usize,
    /// Tree expansion rounds.
    #[serde(default = "four")]
    pub depth: usize,
    /// Tree branching.
    #[serde(default = "eight")]
    pub top_k: usize,
    /// Retrieval store (`.wret`) for `retrieval` / `hybrid` drafters.
    #[serde(default)]
    pub store: Option<PathBuf>,
    /// Retrieval drafter parameters.
    #[serde(default)]
    pub retrieval: Option<wasd_verifiers::RetrievalConfig>,
    /// Hybrid (retrieval / drafter) boundary parameters.
    #[serde(default)]
    pub hybrid: Option<wasd_verifiers::HybridConfig>,
    /// Prefill drafting: `none` (default) or `previous-action` (the episode's previous action
    /// is scored as a draft in the prefill pass; with any `kind`, `none` included; needs an
    /// `exact` or `rho` verifier and no prefill reuse).
    #[serde(default = "none")]
    pub prefill_draft: String,
    /// Tolerance (codec units: bins) within which a previous-action draft token is accepted;
    /// default 0, exact matching (lossless). Lossy above 0, and a dead band around the
    /// previous command rather than an unbiased draft (`docs/specs/verifiers.md` §4).
    #[serde(default)]
    pub prefill_draft_rho: Option<f64>,
}

impl Default for DrafterConfig {
    fn default() -> Self {
        DrafterConfig {
            kind: none(),
            dir: None,
            shape: tree(),
            gamma: 4,
            calibration: None,
            total_tokens: 50,
            depth: 4,
            top_k: 8,
            store: None,
            retrieval: None,
            hybrid: None,
            prefill_draft: none(),
            prefill_draft_rho: None,
        }
    }
}

fn tree() -> String {
    "tree".into()
}
fn four() -> usize {
    4
}
fn fifty() -> usize {
    50
}
fn eight() -> usize {
    8
}

/// `[verifier]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VerifierConfig {
    /// `exact` or `rho`.
    #[serde(default = "exact")]
    pub kind: String,
    /// Tolerance for `rho` (codec units: bins for OpenVLA).
    #[serde(default)]
    pub rho: Option<f64>,
    /// KERV parameters (`kind = "kerv"`).
    #[serde(default)]
    pub kerv: Option<wasd_verifiers::KervConfig>,
    /// HeiSD parameters (`kind = "heisd"`).
    #[serde(default)]
    pub heisd: Option<wasd_verifiers::HeiSdConfig>,
}

impl Default for VerifierConfig {
    fn default() -> Self {
        VerifierConfig {
            kind: exact(),
            rho: None,
            kerv: None,
            heisd: None,
        }
    }
}

fn exact() -> String {
    "exact".into()
}

/// `[runtime]`: ONNX Runtime session options for every model of the policy, and how one query
/// is scheduled. The defaults are the settings `wasd bench` measured best on the bundled
/// models (`docs/results/bench-libero-object.md`); each key only changes speed, never outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeConfig {
    /// Graph optimization level: `disable`, `basic`, `extended`, `layout` or `all`.
    #[serde(default = "all")]
    pub optimization: String,
    /// ONNX Runtime's memory-pattern planning.
    #[serde(default = "yes")]
    pub memory_pattern: bool,
    /// ONNX Runtime's CPU arena allocator.
    #[serde(default = "yes")]
    pub cpu_arena: bool,
    /// MatMul/Gemm weight pre-packing.
    #[serde(default = "yes")]
    pub prepacking: bool,
    /// Whether idle intra-op threads spin (only with `target.intra_threads > 1`).
    #[serde(default = "yes")]
    pub spinning: bool,
    /// Run the world bias on a second thread while the vision encoder runs (they are
    /// independent; outputs are identical). Unset: the environment variable
    /// `WASD_CONCURRENT_WORLD_BIAS` (`1` = on), else off. It can save at most the vision
    /// encoder's time, and only while a core is idle: on the shared 2-core machine of
    /// `docs/results/bench-libero-object.md` it measured no gain, so it is opt-in. A server
    /// with several workers already keeps every core busy: leave it off there.
    #[serde(default)]
    pub concurrent_world_bias: Option<bool>,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            optimization: all(),
            memory_pattern: true,
            cpu_arena: true,
            prepacking: true,
            spinning: true,
            concurrent_world_bias: None,
        }
    }
}

fn all() -> String {
    "all".into()
}
fn yes() -> bool {
    true
}

impl RuntimeConfig {
    /// Whether the world bias runs beside the vision encoder (see the field's docs).
    pub fn concurrent_world_bias(&self) -> bool {
        self.concurrent_world_bias.unwrap_or_else(|| {
            std::env::var("WASD_CONCURRENT_WORLD_BIAS").is_ok_and(|v| v.trim() == "1")
        })
    }
}

/// A whole policy config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Optional display name.
    #[serde(default)]
    pub name: Option<String>,
    /// The target.
    pub target: TargetConfig,
    /// The world bias.
    #[serde(default)]
    pub world_bias: WorldBiasConfig,
    /// The drafter (none = autoregressive).
    #[serde(default)]
    pub drafter: DrafterConfig,
    /// The verifier.
    #[serde(default)]
    pub verifier: VerifierConfig,
    /// ONNX Runtime session options and the query schedule.
    #[serde(default)]
    pub runtime: RuntimeConfig,
    /// `[server]`: settings of `wasd serve`, read by `wasd-server` and ignored by the policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub server: Option<toml::Table>,
    /// Where the file was read from (paths resolve against its folder).
    #[serde(skip)]
    pub base: PathBuf,
    /// The config file itself (for error messages).
    #[serde(skip)]
    pub path: PathBuf,
}

/// A policy over the concrete ONNX target, other parts chosen at run time.
pub type OnnxPolicy = Policy<
    OnnxTarget,
    Box<dyn Drafter + Send>,
    Box<dyn Verifier + Send>,
    Box<dyn WorldBias + Send>,
>;

/// A policy over target `T` with boxed drafter, verifier and world bias.
pub type BoxedPartsPolicy<T> =
    Policy<T, Box<dyn Drafter + Send>, Box<dyn Verifier + Send>, Box<dyn WorldBias + Send>>;

/// A policy whose parts are chosen at run time.
pub type DynPolicy = Policy<
    Box<dyn TargetModel + Send>,
    Box<dyn Drafter + Send>,
    Box<dyn Verifier + Send>,
    Box<dyn WorldBias + Send>,
>;

impl PolicyConfig {
    /// Reads a TOML config file.
    pub fn load(path: &Path) -> Result<PolicyConfig, AdapterError> {
        Self::load_with_overrides(path, "")
    }

    /// Reads a TOML config file with `overrides` (TOML text) merged over it before it is
    /// checked: tables merge key by key, any other value replaces the file's. This is how a tool
    /// derives a variant of a user's config without writing a file, e.g. HeiSD's verify-skip
    /// calibration (`[verifier.heisd.skip]\nenabled = false\n[drafter.retrieval]\ntop_k = 1`).
    /// Paths in either resolve against the file's folder. Empty overrides = [`Self::load`]
    /// (the file parsed directly, so errors keep their line and column).
    pub fn load_with_overrides(path: &Path, overrides: &str) -> Result<PolicyConfig, AdapterError> {
        let err = |reason: String| AdapterError::Config {
            path: path.to_path_buf(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
        let mut cfg = if overrides.trim().is_empty() {
            Self::parse(&text).map_err(err)?
        } else {
            let mut table: toml::Table = text
                .parse()
                .map_err(|e: toml::de::Error| err(e.to_string()))?;
            let over: toml::Table = overrides
                .parse()
                .map_err(|e: toml::de::Error| err(format!("overrides: {e}")))?;
            merge_tables(&mut table, over);
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| err(format!("with the overrides: {e}")))?
        };
        cfg.base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        cfg.path = path.to_path_buf();
        Ok(cfg)
    }

    /// Parses TOML text (paths then resolve against the current directory).
    pub fn parse(text: &str) -> Result<PolicyConfig, String> {
        toml::from_str(text).map_err(|e| e.to_string())
    }

    pub(crate) fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base.join(p)
        }
    }

    /// The target directory, resolved.
    pub fn target_dir(&self) -> PathBuf {
        self.resolve(&self.target.dir)
    }

    /// The target's robot-state input (`proprio` in its manifest), if it declares one: read from
    /// the manifest alone, without loading any model.
    pub fn target_proprio(&self) -> Result<Option<crate::ProprioSpec>, AdapterError> {
        Ok(wasd_onnx::manifest::Manifest::load(&self.target_dir())?.proprio)
    }

    /// The directory the world bias is read from, resolved (`None` for `kind = "none"`).
    pub fn world_bias_dir(&self) -> Option<PathBuf> {
        if self.world_bias.kind == "none" {
            return None;
        }
        Some(
            self.world_bias
                .dir
                .as_ref()
                .map(|d| self.resolve(d))
                .unwrap_or_else(|| self.target_dir()),
        )
    }

    /// Whether `other` runs the same target with the same world bias: the same directories however
    /// they are spelled (each config resolves its paths against its own file's directory; both are
    /// compared canonicalized where they exist) and the same world-bias kind. The AR run of such a
    /// config is the lossless reference of its speculative runs.
    pub fn same_model_as(&self, other: &PolicyConfig) -> bool {
        fn canon(p: PathBuf) -> PathBuf {
            std::fs::canonicalize(&p).unwrap_or(p)
        }
        canon(self.target_dir()) == canon(other.target_dir())
            && self.world_bias.kind == other.world_bias.kind
            && self.world_bias_dir().map(canon) == other.world_bias_dir().map(canon)
    }

    /// A short label: `name`, or one derived from the parts.
    pub fn label(&self) -> String {
        if let Some(n) = &self.name {
            return n.clone();
        }
        let wb = if self.world_bias.kind == "none" {
            ""
        } else {
            "WA "
        };
        let v = match (self.verifier.kind.as_str(), self.verifier.rho) {
            ("rho", Some(r)) => format!("rho={r}"),
            (k, _) => k.to_string(),
        };
        let prior = match (
            self.drafter.prefill_draft.as_str(),
            self.drafter.prefill_draft_rho,
        ) {
            ("none", _) => String::new(),
            (_, Some(r)) if r > 0.0 => format!(" + prefill draft rho={r}"),
            _ => " + prefill draft exact".to_string(),
        };
        if self.drafter.kind == "none" {
            return format!("{wb}AR{prior}");
        }
        format!(
            "{wb}{} {} {}{prior}",
            self.drafter.kind, self.drafter.shape, v
        )
    }

    pub(crate) fn err(&self, reason: impl Into<String>) -> AdapterError {
        AdapterError::Config {
            path: self.path.clone(),
            reason: reason.into(),
        }
    }
}

/// Merges `over` into `base`: tables recursively, other values replaced.
fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge_tables(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

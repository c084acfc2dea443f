//! `manifest.json` of a model directory (format `wasd-model/1`; `docs/MODEL_CONTRACT.md`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::OnnxError;

/// The format string every manifest carries.
pub const FORMAT: &str = "wasd-model/1";

/// The contract features this build implements, the values a manifest's `requires` may name
/// (contract 8): `prompt_window`, a drafter that prefills only the prompt's last rows (6.6);
/// `proprio`, a target whose vision encoder also takes a robot-state vector (6.1, 8).
pub const FEATURES: &[&str] = &["prompt_window", "proprio"];

/// The name of the vision encoder's robot-state input (contract 6.1).
pub const PROPRIO_INPUT: &str = "proprio";

/// One dimension of a declared tensor: fixed, or a symbol (dynamic).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    /// A fixed size.
    Fixed(u64),
    /// A symbolic (dynamic) size.
    Symbol(String),
}

/// A declared tensor.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// Name.
    pub name: String,
    /// dtype (`float32`, `int64`, …).
    pub dtype: String,
    /// Dimensions.
    pub shape: Vec<Dim>,
}

impl TensorSpec {
    /// `float32 [batch, 3, 64, 64]`.
    pub fn describe(&self) -> String {
        let dims: Vec<String> = self
            .shape
            .iter()
            .map(|d| match d {
                Dim::Fixed(n) => n.to_string(),
                Dim::Symbol(s) => s.clone(),
            })
            .collect();
        format!("{} [{}]", self.dtype, dims.join(", "))
    }
}

/// Declared inputs and outputs of one file.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct TensorTable {
    /// Inputs.
    #[serde(default)]
    pub inputs: Vec<TensorSpec>,
    /// Outputs.
    #[serde(default)]
    pub outputs: Vec<TensorSpec>,
}

/// Image preprocessing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageSpec {
    /// Model input height.
    pub height: usize,
    /// Model input width.
    pub width: usize,
    /// Channels (3).
    pub channels: usize,
    /// `NCHW`.
    #[serde(default = "nchw")]
    pub layout: String,
    /// Per-channel mean (after rescale).
    pub mean: Vec<f32>,
    /// Per-channel std.
    pub std: Vec<f32>,
    /// Multiplier applied to u8 pixels first (1/255).
    #[serde(default = "inv255")]
    pub rescale: f32,
}

fn nchw() -> String {
    "NCHW".into()
}
fn inv255() -> f32 {
    1.0 / 255.0
}

/// Decoder sizes and capabilities.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderSpec {
    /// Layers (one `past_key_values.{i}` pair each).
    pub num_layers: usize,
    /// Attention heads.
    #[serde(default)]
    pub num_attention_heads: Option<usize>,
    /// KV heads.
    pub num_kv_heads: usize,
    /// Head dimension.
    pub head_dim: usize,
    /// Logit width.
    pub vocab_size: usize,
    /// Largest position id.
    #[serde(default)]
    pub max_positions: Option<usize>,
    /// `bias` (additive attention bias input, trees supported) or `mask` (chains only).
    #[serde(default = "bias")]
    pub attention: String,
    /// Does the decoder output `hidden_states`?
    #[serde(default)]
    pub hidden_states: bool,
}

fn bias() -> String {
    "bias".into()
}

/// Prompt template and special tokens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptSpec {
    /// Template with `{instruction}`.
    pub template: String,
    /// Lower-case the instruction first.
    #[serde(default)]
    pub lowercase: bool,
    /// BOS id.
    pub bos_token_id: u32,
    /// EOS id.
    pub eos_token_id: u32,
    /// Token appended when the prompt does not end with it (OpenVLA's 29871 rule).
    #[serde(default)]
    pub append_token_id: Option<u32>,
    /// Order of the prefill segments: `bos`, `image`, `text`.
    pub layout: Vec<String>,
}

/// Normalization statistics of one dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NormStatsSpec {
    /// 1st percentiles.
    pub q01: Vec<f64>,
    /// 99th percentiles.
    pub q99: Vec<f64>,
    /// Un-normalized DoFs (default: all).
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
}

/// The action codec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpec {
    /// `openvla_bins`, `univla_codebook` or `actioncodec_chunk`.
    pub codec: String,
    /// Vocabulary base (OpenVLA bins).
    #[serde(default)]
    pub vocab_base: Option<u32>,
    /// Bin edges.
    #[serde(default)]
    pub bins: Option<usize>,
    /// Action dimension.
    pub dims: usize,
    /// Statistics per unnorm key.
    #[serde(default)]
    pub norm_stats: BTreeMap<String, NormStatsSpec>,
    /// Key used when a request names none.
    #[serde(default)]
    pub default_unnorm_key: Option<String>,
    /// Codebook decoders: first token id of the codes.
    #[serde(default)]
    pub token_offset: Option<u32>,
    /// Codebook size.
    #[serde(default)]
    pub codebook_size: Option<usize>,
    /// Tokens per action for codebook codecs.
    #[serde(default)]
    pub tokens_per_action: Option<usize>,
    /// Actions per decoded chunk (codebook codecs).
    #[serde(default)]
    pub chunk: Option<usize>,
    /// Codebook decoder file (ONNX), relative to the model directory.
    #[serde(default)]
    pub decoder: Option<String>,
}

/// SpatialAlign settings of a split WAB.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpatialAlignSpec {
    /// `bilinear`.
    pub mode: String,
    /// Must be false.
    pub align_corners: bool,
    /// Latent grid.
    pub from: [usize; 2],
    /// Patch grid.
    pub to: [usize; 2],
}

/// World-bias settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldBiasSpec {
    /// Width `C` of the world tokens.
    #[serde(default)]
    pub width: Option<usize>,
    /// SpatialAlign of the split form.
    #[serde(default)]
    pub spatial_align: Option<SpatialAlignSpec>,
}

/// A target's proprioceptive input (`manifest.proprio`, contract 8): the vision encoder takes a
/// second input `proprio`, float32 `[batch, dim]`, next to `pixel_values`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ProprioSpec {
    /// Values per query (>= 1).
    pub dim: usize,
    /// What the values are (e.g. `gripper_qpos`); named in errors.
    pub name: String,
    /// Where the values come from and how they are scaled (informative).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
}

/// Why a robot-state vector cannot be fed to a target that declares `proprio`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProprioError {
    /// The model needs proprio and none was given.
    #[error("model '{model}' needs proprio {name} [{dim}], got none; pass {dim} values: `--proprio a,b` (wasd act), the `proprio` request field (wasd serve), `proprio=[...]` (Python)")]
    Missing {
        /// Model name.
        model: String,
        /// `proprio.name`.
        name: String,
        /// `proprio.dim`.
        dim: usize,
    },
    /// The vector has the wrong length.
    #[error("model '{model}' needs proprio {name} [{dim}], got {got} values; pass exactly {dim}: `--proprio a,b` (wasd act), the `proprio` request field (wasd serve), `proprio=[...]` (Python)")]
    Length {
        /// Model name.
        model: String,
        /// `proprio.name`.
        name: String,
        /// `proprio.dim`.
        dim: usize,
        /// Values given.
        got: usize,
    },
    /// A value is NaN or infinite.
    #[error("model '{model}': proprio {name}[{index}] is {value}; every value must be finite")]
    NotFinite {
        /// Model name.
        model: String,
        /// `proprio.name`.
        name: String,
        /// The first offending position.
        index: usize,
        /// Its value.
        value: f32,
    },
}

impl ProprioSpec {
    /// Checks a robot-state vector for the model `model`: exactly `dim` finite values.
    pub fn check(&self, model: &str, values: &[f32]) -> Result<(), ProprioError> {
        if values.is_empty() {
            return Err(ProprioError::Missing {
                model: model.into(),
                name: self.name.clone(),
                dim: self.dim,
            });
        }
        if values.len() != self.dim {
            return Err(ProprioError::Length {
                model: model.into(),
                name: self.name.clone(),
                dim: self.dim,
                got: values.len(),
            });
        }
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ProprioError::NotFinite {
                model: model.into(),
                name: self.name.clone(),
                index,
                value,
            });
        }
        Ok(())
    }

    /// `gripper_qpos [2]`.
    pub fn describe(&self) -> String {
        format!("{} [{}]", self.name, self.dim)
    }
}

/// A target model directory's manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `wasd-model/1`.
    pub format: String,
    /// `target` or `drafter`.
    pub kind: String,
    /// Model name.
    pub name: String,
    /// Files by role.
    pub files: BTreeMap<String, String>,
    /// Image preprocessing (targets).
    #[serde(default)]
    pub image: Option<ImageSpec>,
    /// Patch grid (targets).
    #[serde(default)]
    pub patch_grid: Option<[usize; 2]>,
    /// Hidden width.
    pub hidden_size: usize,
    /// Decoder.
    #[serde(default)]
    pub decoder: Option<DecoderSpec>,
    /// Prompt (targets).
    #[serde(default)]
    pub prompt: Option<PromptSpec>,
    /// Action codec (targets).
    #[serde(default)]
    pub action: Option<ActionSpec>,
    /// World bias (targets with a WAB).
    #[serde(default)]
    pub world_bias: Option<WorldBiasSpec>,
    /// Robot-state input of the vision encoder (targets; contract 8). Absent: the model takes
    /// none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub proprio: Option<ProprioSpec>,
    /// Drafter: the target it was distilled from.
    #[serde(default)]
    pub target: Option<String>,
    /// Drafter: vocabulary size.
    #[serde(default)]
    pub vocab_size: Option<usize>,
    /// Drafter style (`eagle`).
    #[serde(default)]
    pub style: Option<String>,
    /// Drafter: it attends to the last `prompt_window` rows of the prompt only (its prefill per
    /// action covers those rows; contract 6.6). Absent: the whole prompt.
    #[serde(default)]
    pub prompt_window: Option<usize>,
    /// Features beyond the base contract that this model relies on (contract 8, e.g.
    /// `["prompt_window"]`): a loader that does not implement one must refuse the model rather
    /// than ignore the keys that need it. This build implements [`FEATURES`].
    #[serde(default)]
    pub requires: Vec<String>,
    /// Declared tensors per file name.
    #[serde(default)]
    pub tensors: BTreeMap<String, TensorTable>,
    /// Where it was read from.
    #[serde(skip)]
    pub dir: PathBuf,
}

impl Manifest {
    /// Reads `dir/manifest.json`.
    pub fn load(dir: &Path) -> Result<Manifest, OnnxError> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).map_err(|e| OnnxError::Manifest {
            path: path.clone(),
            reason: format!("cannot read: {e}"),
        })?;
        let mut m: Manifest = serde_json::from_str(&text).map_err(|e| OnnxError::Manifest {
            path: path.clone(),
            reason: format!("invalid JSON: {e}"),
        })?;
        if m.format != FORMAT {
            return Err(OnnxError::Manifest {
                path,
                reason: format!("format is `{}`, expected `{FORMAT}`", m.format),
            });
        }
        if let Some(f) = m.requires.iter().find(|f| !FEATURES.contains(&f.as_str())) {
            return Err(OnnxError::Manifest {
                path,
                reason: format!(
                    "requires `{f}`, which this build of wasd does not implement (it implements: \
                     {}); use a newer wasd",
                    FEATURES.join(", ")
                ),
            });
        }
        if let Some(p) = &m.proprio {
            if p.dim == 0 {
                return Err(OnnxError::Manifest {
                    path,
                    reason: "`proprio.dim` must be an integer >= 1".into(),
                });
            }
            if p.name.trim().is_empty() {
                return Err(OnnxError::Manifest {
                    path,
                    reason: "`proprio.name` must be a non-empty string".into(),
                });
            }
        }
        m.dir = dir.to_path_buf();
        Ok(m)
    }

    /// An error about this manifest.
    pub fn error(&self, reason: impl Into<String>) -> OnnxError {
        OnnxError::Manifest {
            path: self.dir.join("manifest.json"),
            reason: reason.into(),
        }
    }

    /// The path of the file with `role`, if declared.
    pub fn file(&self, role: &str) -> Option<PathBuf> {
        self.files.get(role).map(|f| self.dir.join(f))
    }

    /// The path of a required file.
    pub fn require_file(&self, role: &str) -> Result<PathBuf, OnnxError> {
        self.file(role)
            .ok_or_else(|| self.error(format!("`files.{role}` is required")))
    }

    /// Declared tensors of the file with `role`.
    pub fn tensors_of(&self, role: &str) -> Option<&TensorTable> {
        let f = self.files.get(role)?;
        let name = Path::new(f).file_name()?.to_str()?;
        self.tensors.get(f).or_else(|| self.tensors.get(name))
    }

    /// A required section.
    pub fn section<'a, T>(&self, v: &'a Option<T>, name: &str) -> Result<&'a T, OnnxError> {
        v.as_ref()
            .ok_or_else(|| self.error(format!("`{name}` is required for a {}", self.kind)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `dir/manifest.json` = the tiny fixture drafter's manifest with `requires` set.
    fn with_requires(name: &str, requires: &[&str]) -> PathBuf {
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/tiny/drafter");
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fixture.join("manifest.json")).unwrap())
                .unwrap();
        m["requires"] = serde_json::json!(requires);
        let dir = std::env::temp_dir().join(format!("wasd-requires-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("manifest.json"), m.to_string()).unwrap();
        dir
    }

    #[test]
    fn proprio_check_names_the_model_and_what_it_needs() {
        let p = ProprioSpec {
            dim: 2,
            name: "gripper_qpos".into(),
            source: None,
        };
        assert_eq!(p.check("m", &[0.04, -0.04]), Ok(()));
        assert_eq!(
            p.check("m", &[]).unwrap_err().to_string(),
            "model 'm' needs proprio gripper_qpos [2], got none; pass 2 values: `--proprio a,b` \
             (wasd act), the `proprio` request field (wasd serve), `proprio=[...]` (Python)"
        );
        assert_eq!(
            p.check("m", &[0.1; 3]).unwrap_err().to_string(),
            "model 'm' needs proprio gripper_qpos [2], got 3 values; pass exactly 2: `--proprio \
             a,b` (wasd act), the `proprio` request field (wasd serve), `proprio=[...]` (Python)"
        );
        assert!(matches!(
            p.check("m", &[0.1, f32::NAN]),
            Err(ProprioError::NotFinite { index: 1, .. })
        ));
        // Absent from a manifest's JSON: none; present: dim and name required.
        let none: Manifest = serde_json::from_str(
            r#"{"format": "wasd-model/1", "kind": "target", "name": "x", "files": {}, "hidden_size": 8}"#,
        )
        .unwrap();
        assert!(none.proprio.is_none());
        assert!(!serde_json::to_string(&none).unwrap().contains("proprio"));
        let bad = r#"{"format": "wasd-model/1", "kind": "target", "name": "x", "files": {}, "hidden_size": 8, "proprio": {"name": "q"}}"#;
        assert!(serde_json::from_str::<Manifest>(bad)
            .unwrap_err()
            .to_string()
            .contains("dim"));
        assert!(FEATURES.contains(&"proprio"));
    }

    /// A manifest may name the features it relies on: known ones load, an unknown one is refused
    /// with an error that names it and what this build implements (instead of the key that needs
    /// it being ignored, as a build without `requires` does).
    #[test]
    fn requires_names_features_and_unknown_ones_are_refused() {
        let ok = with_requires("known", &["prompt_window"]);
        assert_eq!(Manifest::load(&ok).unwrap().requires, ["prompt_window"]);
        let bad = with_requires("unknown", &["prompt_window", "draft_cache_v2"]);
        let e = Manifest::load(&bad).unwrap_err().to_string();
        assert!(
            e.contains("`draft_cache_v2`") && e.contains("implements: prompt_window"),
            "{e}"
        );
        let none = with_requires("none", &[]);
        assert!(Manifest::load(&none).unwrap().requires.is_empty());
        for d in [ok, bad, none] {
            std::fs::remove_dir_all(d).unwrap();
        }
    }
}

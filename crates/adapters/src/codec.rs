//! Action codecs from a manifest's `action` section.

use wasd_onnx::manifest::Manifest;
use wasd_spec_loop::{ActionCodec, NormStats, OpenVlaCodec};

use crate::AdapterError;

/// Builds the manifest's codec, un-normalizing with `unnorm_key` (or the manifest default; no
/// statistics at all gives normalized actions). An unknown key is an error naming the known
/// ones.
pub fn codec_from_manifest(
    m: &Manifest,
    unnorm_key: Option<&str>,
) -> Result<Box<dyn ActionCodec>, AdapterError> {
    let a = m.section(&m.action, "action")?;
    match a.codec.as_str() {
        "openvla_bins" => {
            let base = a
                .vocab_base
                .ok_or_else(|| m.error("action.vocab_base is required for openvla_bins"))?;
            let mut c = OpenVlaCodec::new(base, a.bins.unwrap_or(256), a.dims)?;
            let key = unnorm_key.or(a.default_unnorm_key.as_deref());
            if let Some(key) = key {
                let s = a.norm_stats.get(key).ok_or_else(|| {
                    AdapterError::Incompatible(format!(
                        "unknown unnorm_key `{key}` (the model has: {})",
                        a.norm_stats.keys().cloned().collect::<Vec<_>>().join(", ")
                    ))
                })?;
                let mask = s.mask.clone().unwrap_or_else(|| vec![true; a.dims]);
                c = c.with_norm(NormStats {
                    q01: s.q01.clone(),
                    q99: s.q99.clone(),
                    mask,
                })?;
            }
            Ok(Box::new(c))
        }
        other => Err(m
            .error(format!(
                "action codec `{other}` is not supported (openvla_bins)"
            ))
            .into()),
    }
}

//! Action codecs from a manifest's `action` section.

use wasd_onnx::manifest::{ActionSpec, Manifest};
use wasd_onnx::RuntimeOptions;
use wasd_spec_loop::{ActionCodec, NormStats, OpenVlaCodec};

use crate::codebook::CodebookCodec;
use crate::AdapterError;

/// Builds the manifest's codec, un-normalizing with `unnorm_key` (or the manifest default; no
/// statistics at all gives normalized actions). An unknown key is an error naming the known
/// ones.
///
/// Codecs: `openvla_bins` ([`OpenVlaCodec`]), `univla_codebook` and `actioncodec_chunk`
/// ([`CodebookCodec`], which loads `action.decoder` from the manifest's directory with default
/// runtime options).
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
            if let Some(norm) = norm_stats_from_spec(a, unnorm_key)? {
                c = c.with_norm(norm)?;
            }
            Ok(Box::new(c))
        }
        "univla_codebook" | "actioncodec_chunk" => Ok(Box::new(CodebookCodec::from_manifest(
            m,
            unnorm_key,
            &RuntimeOptions::default(),
        )?)),
        other => Err(m
            .error(format!(
                "action codec `{other}` is not supported (openvla_bins, univla_codebook, \
                 actioncodec_chunk)"
            ))
            .into()),
    }
}

/// The statistics for `unnorm_key` (or the section's default key); `None` when neither names
/// one. The mask defaults to every DoF.
pub(crate) fn norm_stats_from_spec(
    a: &ActionSpec,
    unnorm_key: Option<&str>,
) -> Result<Option<NormStats>, AdapterError> {
    let Some(key) = unnorm_key.or(a.default_unnorm_key.as_deref()) else {
        return Ok(None);
    };
    let s = a.norm_stats.get(key).ok_or_else(|| {
        AdapterError::Incompatible(format!(
            "unknown unnorm_key `{key}` (the model has: {})",
            a.norm_stats.keys().cloned().collect::<Vec<_>>().join(", ")
        ))
    })?;
    let mask = s.mask.clone().unwrap_or_else(|| vec![true; a.dims]);
    Ok(Some(NormStats {
        q01: s.q01.clone(),
        q99: s.q99.clone(),
        mask,
    }))
}

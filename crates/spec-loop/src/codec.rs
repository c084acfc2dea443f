//! Action codecs: how action tokens map to continuous actions, and how far apart two tokens are.
//!
//! The [`OpenVlaCodec`] reproduces OpenVLA's `ActionTokenizer` exactly (spec
//! `docs/specs/interfaces.md` §1.2): 256 uniform bin edges over [-1, 1], `token = V − digitize(a)`,
//! decoding through the 255 bin centres with `clip(V − token − 1, 0, 254)` (so ids `V−256` and
//! `V−255` decode to the same centre), then un-normalization with the q01/q99 statistics on the
//! masked DoFs. The vocabulary base `V` is a parameter (32000 for OpenVLA-7B), so small models
//! can use the same mapping.

/// Errors from encoding or decoding actions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// The token sequence has the wrong length.
    #[error("expected {expected} action tokens, got {got}")]
    WrongTokenCount {
        /// Tokens per action.
        expected: usize,
        /// Tokens given.
        got: usize,
    },
    /// The action vector has the wrong length.
    #[error("expected an action of {expected} values, got {got}")]
    WrongActionDim {
        /// Action dimension.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// A token is outside the codec's action-token range (strict decoding only).
    #[error("token {token} at position {position} is not an action token (range {lo}..={hi})")]
    NotAnActionToken {
        /// Offending token.
        token: u32,
        /// Its position in the action.
        position: usize,
        /// Lowest action token.
        lo: u32,
        /// Highest action token.
        hi: u32,
    },
    /// Normalization statistics are inconsistent.
    #[error("invalid normalization statistics: {0}")]
    BadStats(String),
    /// The codec's decoder (a model) failed.
    #[error("action decoder failed: {0}")]
    Decoder(String),
    /// The codec cannot do this (e.g. encode without an encoder).
    #[error("unsupported by this codec: {0}")]
    Unsupported(String),
    /// A value is NaN or infinite.
    #[error("action value {index} is not finite ({value})")]
    NonFinite {
        /// Index of the value.
        index: usize,
        /// The value.
        value: f64,
    },
}

/// Maps between action tokens and continuous actions, and measures token distance.
///
/// Implementations must be cheap to call from the verifier hot path (`is_action_token`,
/// `distance`).
pub trait ActionCodec: Send + Sync {
    /// Tokens that make one action (7 for OpenVLA, 4 for UniVLA, 16 for ActionCodec).
    fn tokens_per_action(&self) -> usize;

    /// Length of the decoded continuous action.
    fn action_dim(&self) -> usize;

    /// Is `token` one of this codec's action tokens?
    fn is_action_token(&self, token: u32) -> bool;

    /// Distance between two candidate tokens for position `prefix.len()` of the action, in the
    /// codec's own unit ([`ActionCodec::distance_unit`]): bins for ordered-bin codecs,
    /// decoded-action distance for codebooks, where bin distance means nothing. `None` when the
    /// two are not comparable (either is not an action token): callers then require equality.
    fn distance(&self, prefix: &[u32], a: u32, b: u32) -> Option<f64>;

    /// Name of the unit [`ActionCodec::distance`] returns, for reports.
    fn distance_unit(&self) -> &'static str {
        "bins"
    }

    /// The action DoF that token position `position` encodes, when positions map to DoFs one
    /// to one (OpenVLA); `None` for codecs whose tokens encode the chunk jointly.
    fn dof_of_position(&self, position: usize) -> Option<usize> {
        (self.tokens_per_action() == self.action_dim() && position < self.action_dim())
            .then_some(position)
    }

    /// Decodes a full action. Follows the reference implementation's treatment of out-of-range
    /// ids (OpenVLA clamps them); see the codec's docs.
    fn decode(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError>;

    /// Encodes a continuous (un-normalized) action into tokens.
    fn encode(&self, action: &[f64]) -> Result<Vec<u32>, CodecError>;
}

impl<C: ActionCodec + ?Sized> ActionCodec for &C {
    fn tokens_per_action(&self) -> usize {
        (**self).tokens_per_action()
    }
    fn action_dim(&self) -> usize {
        (**self).action_dim()
    }
    fn is_action_token(&self, token: u32) -> bool {
        (**self).is_action_token(token)
    }
    fn distance(&self, prefix: &[u32], a: u32, b: u32) -> Option<f64> {
        (**self).distance(prefix, a, b)
    }
    fn distance_unit(&self) -> &'static str {
        (**self).distance_unit()
    }
    fn dof_of_position(&self, position: usize) -> Option<usize> {
        (**self).dof_of_position(position)
    }
    fn decode(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError> {
        (**self).decode(tokens)
    }
    fn encode(&self, action: &[f64]) -> Result<Vec<u32>, CodecError> {
        (**self).encode(action)
    }
}

impl<C: ActionCodec + ?Sized> ActionCodec for Box<C> {
    fn tokens_per_action(&self) -> usize {
        (**self).tokens_per_action()
    }
    fn action_dim(&self) -> usize {
        (**self).action_dim()
    }
    fn is_action_token(&self, token: u32) -> bool {
        (**self).is_action_token(token)
    }
    fn distance(&self, prefix: &[u32], a: u32, b: u32) -> Option<f64> {
        (**self).distance(prefix, a, b)
    }
    fn distance_unit(&self) -> &'static str {
        (**self).distance_unit()
    }
    fn dof_of_position(&self, position: usize) -> Option<usize> {
        (**self).dof_of_position(position)
    }
    fn decode(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError> {
        (**self).decode(tokens)
    }
    fn encode(&self, action: &[f64]) -> Result<Vec<u32>, CodecError> {
        (**self).encode(action)
    }
}

/// Per-DoF normalization statistics (`dataset_statistics.json` → `action`).
#[derive(Debug, Clone, PartialEq)]
pub struct NormStats {
    /// 1st percentile per DoF.
    pub q01: Vec<f64>,
    /// 99th percentile per DoF.
    pub q99: Vec<f64>,
    /// Which DoFs are un-normalized; OpenVLA's EEF_POS datasets leave the gripper (last) out.
    pub mask: Vec<bool>,
}

impl NormStats {
    /// Statistics with the default mask (every DoF but the last, as for OpenVLA's LIBERO and
    /// Bridge datasets).
    pub fn eef_pos(q01: Vec<f64>, q99: Vec<f64>) -> Self {
        let n = q01.len();
        let mask = (0..n).map(|i| i + 1 < n).collect();
        NormStats { q01, q99, mask }
    }

    /// Checks that the statistics cover `dims` DoFs with finite quantiles.
    pub fn validate(&self, dims: usize) -> Result<(), CodecError> {
        if self.q01.len() != dims || self.q99.len() != dims || self.mask.len() != dims {
            return Err(CodecError::BadStats(format!(
                "q01/q99/mask have lengths {}/{}/{}, expected {dims}",
                self.q01.len(),
                self.q99.len(),
                self.mask.len()
            )));
        }
        for i in 0..dims {
            if !self.q01[i].is_finite() || !self.q99[i].is_finite() {
                return Err(CodecError::BadStats(format!(
                    "DoF {i} has a non-finite quantile"
                )));
            }
        }
        Ok(())
    }
}

/// OpenVLA's 256-bin action tokenizer, parameterized by the vocabulary base.
#[derive(Debug, Clone, PartialEq)]
pub struct OpenVlaCodec {
    vocab_base: u32,
    dims: usize,
    edges: Vec<f64>,
    centers: Vec<f64>,
    norm: Option<NormStats>,
}

impl OpenVlaCodec {
    /// OpenVLA-7B: vocabulary base 32000, 256 bins, 7 DoFs, no un-normalization.
    pub fn openvla_7b() -> Self {
        Self::new(32_000, 256, 7).expect("valid constants")
    }

    /// A codec with `bins` uniform edges over [-1, 1] and action ids `vocab_base - bins ..
    /// vocab_base`.
    pub fn new(vocab_base: u32, bins: usize, dims: usize) -> Result<Self, CodecError> {
        if bins < 2 || bins as u64 > vocab_base as u64 || dims == 0 {
            return Err(CodecError::BadStats(format!(
                "need 2 <= bins ({bins}) <= vocab_base ({vocab_base}) and dims ({dims}) > 0"
            )));
        }
        // numpy.linspace(-1, 1, bins): start + i * step, last edge exactly `stop`.
        let step = 2.0 / (bins - 1) as f64;
        let mut edges: Vec<f64> = (0..bins).map(|i| i as f64 * step + -1.0).collect();
        edges[bins - 1] = 1.0;
        let centers = edges.windows(2).map(|w| (w[0] + w[1]) / 2.0).collect();
        Ok(OpenVlaCodec {
            vocab_base,
            dims,
            edges,
            centers,
            norm: None,
        })
    }

    /// Adds un-normalization statistics.
    pub fn with_norm(mut self, norm: NormStats) -> Result<Self, CodecError> {
        norm.validate(self.dims)?;
        self.norm = Some(norm);
        Ok(self)
    }

    /// The vocabulary base `V`.
    pub fn vocab_base(&self) -> u32 {
        self.vocab_base
    }

    /// Number of bin edges (256 for OpenVLA).
    pub fn bins(&self) -> usize {
        self.edges.len()
    }

    /// Lowest action-token id (`V - bins`; encodes +1).
    pub fn first_action_token(&self) -> u32 {
        self.vocab_base - self.edges.len() as u32
    }

    /// Highest action-token id (`V - 1`; encodes -1).
    pub fn last_action_token(&self) -> u32 {
        self.vocab_base - 1
    }

    /// The normalization statistics, if any.
    pub fn norm(&self) -> Option<&NormStats> {
        self.norm.as_ref()
    }

    /// Token for one normalized value: `V − digitize(clip(x, −1, 1), edges)`.
    pub fn encode_normalized_value(&self, x: f64) -> u32 {
        let x = if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) };
        // numpy.digitize(x, bins) with increasing bins: i such that bins[i-1] <= x < bins[i].
        let d = self.edges.partition_point(|&e| e <= x);
        self.vocab_base - d as u32
    }

    /// Normalized value of one token: `centers[clip(V − token − 1, 0, bins − 2)]`. Ids above the
    /// range decode to the lowest centre, ids below it to the highest, as upstream.
    pub fn decode_normalized_value(&self, token: u32) -> f64 {
        let j = (self.vocab_base as i64 - token as i64 - 1).clamp(0, self.centers.len() as i64 - 1);
        self.centers[j as usize]
    }

    /// Normalized action for a token sequence (no un-normalization).
    pub fn decode_normalized(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError> {
        self.check_len(tokens)?;
        Ok(tokens
            .iter()
            .map(|&t| self.decode_normalized_value(t))
            .collect())
    }

    /// Like [`ActionCodec::decode`] but rejects ids outside the action range.
    pub fn decode_strict(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError> {
        for (position, &token) in tokens.iter().enumerate() {
            if !self.is_action_token(token) {
                return Err(CodecError::NotAnActionToken {
                    token,
                    position,
                    lo: self.first_action_token(),
                    hi: self.last_action_token(),
                });
            }
        }
        self.decode(tokens)
    }

    /// `a = 0.5 (n + 1)(q99 − q01) + q01` on masked DoFs; identity without statistics.
    pub fn unnormalize(&self, normalized: &mut [f64]) {
        if let Some(s) = &self.norm {
            for (i, v) in normalized.iter_mut().enumerate() {
                if s.mask[i] {
                    *v = 0.5 * (*v + 1.0) * (s.q99[i] - s.q01[i]) + s.q01[i];
                }
            }
        }
    }

    /// Inverse of [`OpenVlaCodec::unnormalize`] as in OpenVLA training:
    /// `clip(2 (x − q01) / (q99 − q01 + 1e-8) − 1, −1, 1)`, zero where q01 == q99.
    pub fn normalize(&self, raw: &mut [f64]) {
        if let Some(s) = &self.norm {
            for (i, v) in raw.iter_mut().enumerate() {
                if s.mask[i] {
                    *v = if s.q01[i] == s.q99[i] {
                        0.0
                    } else {
                        (2.0 * (*v - s.q01[i]) / (s.q99[i] - s.q01[i] + 1e-8) - 1.0)
                            .clamp(-1.0, 1.0)
                    };
                }
            }
        }
    }

    fn check_len(&self, tokens: &[u32]) -> Result<(), CodecError> {
        if tokens.len() != self.dims {
            return Err(CodecError::WrongTokenCount {
                expected: self.dims,
                got: tokens.len(),
            });
        }
        Ok(())
    }
}

impl ActionCodec for OpenVlaCodec {
    fn tokens_per_action(&self) -> usize {
        self.dims
    }

    fn action_dim(&self) -> usize {
        self.dims
    }

    #[inline]
    fn is_action_token(&self, token: u32) -> bool {
        token >= self.first_action_token() && token < self.vocab_base
    }

    #[inline]
    fn distance(&self, _prefix: &[u32], a: u32, b: u32) -> Option<f64> {
        (self.is_action_token(a) && self.is_action_token(b)).then(|| a.abs_diff(b) as f64)
    }

    fn decode(&self, tokens: &[u32]) -> Result<Vec<f64>, CodecError> {
        let mut a = self.decode_normalized(tokens)?;
        self.unnormalize(&mut a);
        Ok(a)
    }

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
        let mut n = action.to_vec();
        self.normalize(&mut n);
        Ok(n.iter().map(|&x| self.encode_normalized_value(x)).collect())
    }
}

/// LIBERO's gripper post-processing for OpenVLA outputs: map [0, 1] to [−1, +1], binarize by
/// sign, then flip the sign (the datasets use 1 = open; the environment −1 = open).
pub fn libero_gripper(g: f64) -> f64 {
    let s = 2.0 * g - 1.0;
    let b = if s > 0.0 {
        1.0
    } else if s < 0.0 {
        -1.0
    } else {
        0.0
    };
    -b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn golden_encode_values() {
        let c = OpenVlaCodec::openvla_7b();
        let cases = [
            (-1.0, 31999),
            (-0.5, 31936),
            (0.0, 31872),
            (0.004, 31871),
            (0.5, 31808),
            (0.99, 31746),
            (1.0, 31744),
            (7.0, 31744),
            (-7.0, 31999),
        ];
        for (x, tok) in cases {
            assert_eq!(c.encode_normalized_value(x), tok, "encode({x})");
        }
    }

    #[test]
    fn golden_decode_values_and_the_31744_31745_quirk() {
        let c = OpenVlaCodec::openvla_7b();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(c.decode_normalized_value(31744), 0.996078431372549));
        assert_eq!(
            c.decode_normalized_value(31744),
            c.decode_normalized_value(31745)
        );
        assert!(close(c.decode_normalized_value(32000), -0.996078431372549));
        assert!(close(c.decode_normalized_value(31000), 0.996078431372549));
        assert!(close(c.decode_normalized_value(31872), 0.0));
        assert!(close(c.decode_normalized_value(31936), -0.501960784313725));
        assert!(close(c.decode_normalized_value(31808), 0.501960784313725));
        assert!(close(c.decode_normalized_value(31746), 0.988235294117647));
    }

    #[test]
    fn action_token_range_and_distance() {
        let c = OpenVlaCodec::openvla_7b();
        assert!(c.is_action_token(31744) && c.is_action_token(31999));
        assert!(!c.is_action_token(31743) && !c.is_action_token(32000));
        assert_eq!(c.distance(&[], 31800, 31810), Some(10.0));
        assert_eq!(c.distance(&[], 2, 31810), None);
    }

    #[test]
    fn unnormalization_leaves_the_gripper_alone() {
        let q01 = vec![-0.5, -1.0, 0.0, -0.1, -0.2, -0.3, 0.0];
        let q99 = vec![0.5, 1.0, 2.0, 0.1, 0.2, 0.3, 1.0];
        let c = OpenVlaCodec::openvla_7b()
            .with_norm(NormStats::eef_pos(q01.clone(), q99.clone()))
            .unwrap();
        // Bin centre 0.0 (token 31872) maps to the mid-range on masked DoFs.
        let a = c.decode(&[31872; 7]).unwrap();
        for i in 0..6 {
            assert!((a[i] - 0.5 * (q01[i] + q99[i])).abs() < 1e-12);
        }
        assert_eq!(a[6], 0.0);
        // Top centre on the gripper passes through un-normalization unchanged.
        let a = c.decode(&[31744; 7]).unwrap();
        assert!((a[6] - 0.996078431372549).abs() < 1e-12);
        assert!((a[2] - (0.5 * 1.996078431372549 * 2.0)).abs() < 1e-12);
    }

    #[test]
    fn small_vocabulary_base_uses_the_same_mapping() {
        let c = OpenVlaCodec::new(512, 256, 7).unwrap();
        assert_eq!(c.first_action_token(), 256);
        assert_eq!(c.encode_normalized_value(-1.0), 511);
        assert_eq!(c.encode_normalized_value(1.0), 256);
        assert_eq!(
            c.decode_normalized_value(300),
            OpenVlaCodec::openvla_7b().decode_normalized_value(31744 + 44)
        );
    }

    #[test]
    fn wrong_lengths_and_non_finite_values_are_errors() {
        let c = OpenVlaCodec::openvla_7b();
        assert!(matches!(
            c.decode(&[31872; 6]),
            Err(CodecError::WrongTokenCount { .. })
        ));
        assert!(matches!(
            c.encode(&[0.0; 8]),
            Err(CodecError::WrongActionDim { .. })
        ));
        assert!(matches!(
            c.encode(&[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]),
            Err(CodecError::NonFinite { index: 1, .. })
        ));
        assert!(matches!(
            c.decode_strict(&[31872, 2, 31872, 31872, 31872, 31872, 31872]),
            Err(CodecError::NotAnActionToken { position: 1, .. })
        ));
        assert!(OpenVlaCodec::openvla_7b()
            .with_norm(NormStats::eef_pos(vec![0.0; 6], vec![1.0; 6]))
            .is_err());
    }

    #[test]
    fn libero_gripper_post_processing() {
        assert_eq!(libero_gripper(0.996), -1.0); // open in the dataset -> -1 (open) in the env
        assert_eq!(libero_gripper(0.0), 1.0);
        assert_eq!(libero_gripper(0.5), -0.0);
    }
}

//! The per-DoF scalar Kalman filter of KERV (spec `docs/specs/verifiers.md` §2(b), released code
//! `tool_utils.py` `kalman_predict_from_history`).
//!
//! A random walk on token ids: `F = H = 1`, process noise `Q`, measurement noise `R`, initial
//! variance `P0`, state initialised to the oldest measurement. For every measurement `z`:
//!
//! ```text
//! P⁻ = P + Q;   K = P⁻ / (P⁻ + R);   x ← x + K (z − x);   P ← (1 − K) P⁻
//! ```
//!
//! With `F = 1` the one-step prediction (predict length 1) is the filtered estimate after the last
//! measurement. It is a convex combination of the history, so it lies in `[min h, max h]`; with
//! the defaults (`Q = 1`, `R = 1e-3`) the gain is ≈ 0.999 and the rounded prediction equals the
//! last measurement for in-range token ids (a zero-order hold, as the spec notes).

use serde::{Deserialize, Serialize};

/// Noise parameters of the scalar filter. `Default` = the released code's values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct KalmanConfig {
    /// Process noise `Q` (default 1.0).
    pub q: f64,
    /// Measurement noise `R` (default 1e-3).
    pub r: f64,
    /// Initial variance `P0` (default 10.0).
    pub p0: f64,
}

impl Default for KalmanConfig {
    fn default() -> Self {
        KalmanConfig {
            q: 1.0,
            r: 1e-3,
            p0: 10.0,
        }
    }
}

/// The scalar Kalman filter (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalarKalman {
    config: KalmanConfig,
}

impl ScalarKalman {
    /// A filter with the given noise parameters. Negative or non-finite values are replaced by
    /// the defaults, so the gain stays in `[0, 1]`.
    pub fn new(config: KalmanConfig) -> Self {
        let d = KalmanConfig::default();
        let fix = |v: f64, dv: f64| if v.is_finite() && v >= 0.0 { v } else { dv };
        ScalarKalman {
            config: KalmanConfig {
                q: fix(config.q, d.q),
                r: fix(config.r, d.r),
                p0: fix(config.p0, d.p0),
            },
        }
    }

    /// The (sanitised) parameters.
    pub fn config(&self) -> KalmanConfig {
        self.config
    }

    /// Filters `history` (oldest first) and returns the one-step prediction, or `None` for an
    /// empty history.
    pub fn predict(&self, history: impl IntoIterator<Item = f64>) -> Option<f64> {
        let KalmanConfig { q, r, p0 } = self.config;
        let mut it = history.into_iter();
        let first = it.next()?;
        let mut x = first;
        let mut p = p0;
        for z in std::iter::once(first).chain(it) {
            let prior = p + q;
            let denom = prior + r;
            // Q = R = P0 = 0 would divide by zero: the measurement is then taken as is.
            let k = if denom > 0.0 { prior / denom } else { 1.0 };
            x += k * (z - x);
            p = (1.0 - k) * prior;
        }
        Some(x)
    }

    /// Prediction for a token history: filtered, rounded half away from zero, and clamped to
    /// `[min h, max h]` (a no-op for the exact filter, a guard against rounding).
    pub fn predict_token(&self, history: &[u32]) -> Option<u32> {
        let x = self.predict(history.iter().map(|&t| t as f64))?;
        let lo = *history.iter().min()?;
        let hi = *history.iter().max()?;
        Some((x.round().clamp(lo as f64, hi as f64)) as u32)
    }
}

impl Default for ScalarKalman {
    fn default() -> Self {
        ScalarKalman::new(KalmanConfig::default())
    }
}

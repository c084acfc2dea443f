//! HeiSD's kinematic fused metric (spec `docs/specs/verifiers.md` §3(c), "Hybrid boundary").
//!
//! On the last `w` end-effector positions `P ∈ ℝ³`:
//!
//! ```text
//! c  = mean(P);  (u_i, v_i) = projection of P_i − c onto the best-fit plane (PCA)   \[INFER\]
//! (û, v̂) = circle centre: algebraic (Kåsa) fit refined by Gauss–Newton              \[INFER\]
//! R  = (1/w) Σ ‖(u_i, v_i) − (û, v̂)‖                                 mean radius
//! D  = Σ ‖P_{i+1} − P_i‖                                             path length
//! F  = α·clip01((R − R_min)/(R_p95 − R_min)) + (1 − α)·clip01((D − D_min)/(D_p95 − D_min))
//! ```
//!
//! Large `F` (straight, fast) selects retrieval drafting, small `F` (curved, slow) the drafter.
//! Collinear windows have an unbounded radius (`R = ∞`, normalized to 1); a stationary window
//! (no spread) has no circle and is treated as `R = R_p95` (normalized 1) \[INFER\]. The sources
//! conflict on the direction of the metric (one review writes `α/R`); this follows the more
//! detailed note (large radius and displacement → retrieval).
//!
//! The normalization statistics are per suite ([`NormRange::from_samples`] computes them from
//! offline windows); the defaults are placeholders in metres until LIBERO statistics exist.

use serde::{Deserialize, Serialize};

/// A min / 95th-percentile range for clipped min-max normalization.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NormRange {
    /// Minimum of the offline samples.
    pub min: f64,
    /// 95th percentile of the offline samples (values above clip to 1).
    pub p95: f64,
}

impl NormRange {
    /// `clip01((x − min) / (p95 − min))`; `+∞` maps to 1, NaN to 0; a degenerate range maps
    /// values above `min` to 1.
    pub fn normalize(&self, x: f64) -> f64 {
        if x.is_nan() {
            return 0.0;
        }
        let span = self.p95 - self.min;
        if span.is_nan() || span <= 0.0 {
            return if x > self.min { 1.0 } else { 0.0 };
        }
        ((x - self.min) / span).clamp(0.0, 1.0)
    }

    /// Min and 95th percentile (nearest-rank) of the finite samples; `None` when there are none.
    pub fn from_samples(samples: &[f64]) -> Option<NormRange> {
        let mut v: Vec<f64> = samples.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let rank = ((0.95 * v.len() as f64).ceil() as usize).clamp(1, v.len());
        Some(NormRange {
            min: v[0],
            p95: v[rank - 1],
        })
    }
}

/// Parameters of the fused metric and the hybrid boundary. `Default` = the spec's values
/// (`w = 15`, `α = 0.5`) with placeholder statistics and `τ_F = 0.5` (not published).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
#[serde(deny_unknown_fields)]
pub struct FusedMetricConfig {
    /// Window `w` in trajectory points (default 15).
    pub window: usize,
    /// Weight `α` of the radius term (default 0.5).
    pub alpha: f64,
    /// Normalization of the mean radius (per suite; default 0 … 0.10 m, a placeholder).
    pub radius: NormRange,
    /// Normalization of the path length (per suite; default 0 … 0.15 m, a placeholder).
    pub path: NormRange,
    /// Boundary `τ_F`: retrieval when `F ≥ τ_F` (default 0.5; not published).
    pub tau: f64,
}

impl Default for FusedMetricConfig {
    fn default() -> Self {
        FusedMetricConfig {
            window: 15,
            alpha: 0.5,
            radius: NormRange {
                min: 0.0,
                p95: 0.10,
            },
            path: NormRange {
                min: 0.0,
                p95: 0.15,
            },
            tau: 0.5,
        }
    }
}

/// The pieces of one fused-metric evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedMetric {
    /// Mean radius of the fitted circle (`∞` for collinear windows; `R_p95` for stationary).
    pub radius: f64,
    /// Path length `D`.
    pub path_length: f64,
    /// `F ∈ [0, 1]`.
    pub value: f64,
}

impl FusedMetricConfig {
    /// `F` from a radius and a path length (α is clamped to `[0, 1]`).
    pub fn fuse(&self, radius: f64, path_length: f64) -> f64 {
        let a = if self.alpha.is_nan() {
            0.5
        } else {
            self.alpha.clamp(0.0, 1.0)
        };
        a * self.radius.normalize(radius) + (1.0 - a) * self.path.normalize(path_length)
    }

    /// The fused metric of a window of positions (oldest first); `None` with fewer than 2
    /// points.
    pub fn evaluate(&self, points: &[[f64; 3]]) -> Option<FusedMetric> {
        if points.len() < 2 {
            return None;
        }
        let path_length = path_length(points);
        let radius = mean_radius(points).unwrap_or(self.radius.p95);
        Some(FusedMetric {
            radius,
            path_length,
            value: self.fuse(radius, path_length),
        })
    }

    /// Retrieval (`true`) when `F ≥ τ_F`.
    pub fn selects_retrieval(&self, metric: &FusedMetric) -> bool {
        metric.value >= self.tau
    }
}

/// Offline statistics of the fused metric's two terms over every full window of a set of
/// trajectories: what [`FusedMetricConfig::radius`] and [`FusedMetricConfig::path`] are made
/// of for a suite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowStatistics {
    /// Min / 95th percentile of the finite mean radii (collinear and stationary windows left
    /// out); `None` when no window had one.
    pub radius: Option<NormRange>,
    /// Min / 95th percentile of the path lengths; `None` without windows.
    pub path: Option<NormRange>,
    /// Full windows seen.
    pub windows: usize,
    /// Windows without spread (no circle; `R = R_p95` at run time).
    pub stationary: usize,
    /// Collinear windows (`R = ∞`).
    pub collinear: usize,
}

/// The windows the hybrid boundary evaluates: every `window` consecutive points of each
/// trajectory (sliding by one; a trajectory shorter than `window` gives none; `window` below 2
/// is taken as 2, as the drafter does).
pub fn windows<'a>(
    trajectories: &'a [Vec<[f64; 3]>],
    window: usize,
) -> impl Iterator<Item = &'a [[f64; 3]]> + 'a {
    let w = window.max(2);
    trajectories.iter().flat_map(move |t| t.windows(w))
}

/// [`WindowStatistics`] of `trajectories` (positions oldest first, e.g. integrated Δxyz as
/// the hybrid drafter records them) at window `window`.
pub fn window_statistics(trajectories: &[Vec<[f64; 3]>], window: usize) -> WindowStatistics {
    let (mut radii, mut paths) = (Vec::new(), Vec::new());
    let (mut stationary, mut collinear) = (0, 0);
    for w in windows(trajectories, window) {
        paths.push(path_length(w));
        match mean_radius(w) {
            None => stationary += 1,
            Some(r) if r.is_infinite() => collinear += 1,
            Some(r) => radii.push(r),
        }
    }
    WindowStatistics {
        radius: NormRange::from_samples(&radii),
        path: NormRange::from_samples(&paths),
        windows: paths.len(),
        stationary,
        collinear,
    }
}

impl FusedMetricConfig {
    /// `F` of every window of `trajectories` under this configuration (its `window`), in order.
    pub fn values(&self, trajectories: &[Vec<[f64; 3]>]) -> Vec<f64> {
        windows(trajectories, self.window)
            .filter_map(|w| self.evaluate(w).map(|m| m.value))
            .collect()
    }
}

/// `Σ ‖P_{i+1} − P_i‖`.
pub fn path_length(points: &[[f64; 3]]) -> f64 {
    points.windows(2).map(|w| dist3(&w[0], &w[1])).sum()
}

fn dist3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Mean distance of the (plane-projected) points to the fitted circle's centre: `Some(∞)` for
/// collinear points, `None` when the window has no spread (stationary) or fewer than 3 points
/// with spread that could not be fitted.
pub fn mean_radius(points: &[[f64; 3]]) -> Option<f64> {
    let n = points.len() as f64;
    let mut c = [0.0; 3];
    for p in points {
        for k in 0..3 {
            c[k] += p[k] / n;
        }
    }
    let mut cov = [[0.0; 3]; 3];
    for p in points {
        let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        for i in 0..3 {
            for j in 0..3 {
                cov[i][j] += d[i] * d[j] / n;
            }
        }
    }
    let (vals, vecs) = jacobi_eigen(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| vals[b].total_cmp(&vals[a]));
    let (l1, l2) = (vals[order[0]], vals[order[1]]);
    if l1.is_nan() || l1 <= 1e-18 {
        return None; // stationary
    }
    if l2 <= 1e-12 * l1 || points.len() < 3 {
        return Some(f64::INFINITY); // collinear
    }
    let e1 = column(&vecs, order[0]);
    let e2 = column(&vecs, order[1]);
    // Scale to unit spread for conditioning.
    let s = l1.sqrt();
    let uv: Vec<(f64, f64)> = points
        .iter()
        .map(|p| {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            (dot3(&d, &e1) / s, dot3(&d, &e2) / s)
        })
        .collect();
    let (mut a, mut b, mut rho) = kasa_fit(&uv)?;
    // Gauss–Newton on the geometric residuals ‖p − c‖ − ρ.
    for _ in 0..20 {
        let mut jtj = [[0.0; 3]; 3];
        let mut jtr = [0.0; 3];
        for &(u, v) in &uv {
            let d = ((u - a).powi(2) + (v - b).powi(2)).sqrt();
            if d < 1e-15 {
                continue;
            }
            let j = [-(u - a) / d, -(v - b) / d, -1.0];
            let r = d - rho;
            for i in 0..3 {
                jtr[i] += j[i] * r;
                for k in 0..3 {
                    jtj[i][k] += j[i] * j[k];
                }
            }
        }
        let Some(step) = solve3(jtj, [-jtr[0], -jtr[1], -jtr[2]]) else {
            break;
        };
        a += step[0];
        b += step[1];
        rho += step[2];
        if step.iter().all(|x| x.abs() < 1e-12) {
            break;
        }
    }
    if !(a.is_finite() && b.is_finite()) {
        return Some(f64::INFINITY);
    }
    let mean = uv
        .iter()
        .map(|&(u, v)| ((u - a).powi(2) + (v - b).powi(2)).sqrt())
        .sum::<f64>()
        / n;
    Some(mean * s)
}

fn kasa_fit(uv: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
    // Minimize Σ (u² + v² + D u + E v + F)².
    let mut m = [[0.0; 3]; 3];
    let mut rhs = [0.0; 3];
    for &(u, v) in uv {
        let row = [u, v, 1.0];
        let z = -(u * u + v * v);
        for i in 0..3 {
            rhs[i] += row[i] * z;
            for k in 0..3 {
                m[i][k] += row[i] * row[k];
            }
        }
    }
    let [d, e, f] = solve3(m, rhs)?;
    let a = -d / 2.0;
    let b = -e / 2.0;
    let r2 = a * a + b * b - f;
    Some((a, b, r2.max(0.0).sqrt()))
}

fn dot3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn column(m: &[[f64; 3]; 3], j: usize) -> [f64; 3] {
    [m[0][j], m[1][j], m[2][j]]
}

/// Gaussian elimination with partial pivoting; `None` when (nearly) singular.
#[allow(clippy::needless_range_loop)] // index loops read best for 3x3 matrices
fn solve3(mut m: [[f64; 3]; 3], mut b: [f64; 3]) -> Option<[f64; 3]> {
    let scale = m
        .iter()
        .flat_map(|r| r.iter())
        .fold(0.0f64, |s, x| s.max(x.abs()));
    if scale.is_nan() || scale <= 0.0 {
        return None;
    }
    for col in 0..3 {
        let piv = (col..3).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        if m[piv][col].abs() <= 1e-12 * scale {
            return None;
        }
        m.swap(col, piv);
        b.swap(col, piv);
        for r in (col + 1)..3 {
            let f = m[r][col] / m[col][col];
            for k in col..3 {
                m[r][k] -= f * m[col][k];
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = [0.0; 3];
    for i in (0..3).rev() {
        let s: f64 = ((i + 1)..3).map(|k| m[i][k] * x[k]).sum();
        x[i] = (b[i] - s) / m[i][i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Eigen-decomposition of a symmetric 3×3 matrix by cyclic Jacobi rotations; eigenvectors are
/// the columns of the second value.
#[allow(clippy::needless_range_loop)]
fn jacobi_eigen(mut a: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _ in 0..50 {
        let off = a[0][1].powi(2) + a[0][2].powi(2) + a[1][2].powi(2);
        if off < 1e-30 {
            break;
        }
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            if a[p][q].abs() < 1e-300 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for k in 0..3 {
                let akp = a[k][p];
                let akq = a[k][q];
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let apk = a[p][k];
                let aqk = a[q][k];
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
            for row in v.iter_mut() {
                let vkp = row[p];
                let vkq = row[q];
                row[p] = c * vkp - s * vkq;
                row[q] = s * vkp + c * vkq;
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2]], v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_radius_is_recovered_in_a_tilted_plane() {
        let r = 0.03;
        let pts: Vec<[f64; 3]> = (0..15)
            .map(|i| {
                let t = i as f64 * 0.4;
                let (x, y) = (r * t.cos() + 0.2, r * t.sin() - 0.1);
                // tilt the plane: z depends on x
                [x, y * 0.8, 0.5 + y * 0.6]
            })
            .collect();
        let got = mean_radius(&pts).unwrap();
        assert!((got - r).abs() < 1e-9, "{got}");
    }

    #[test]
    fn p95_is_nearest_rank() {
        let s: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        let n = NormRange::from_samples(&s).unwrap();
        assert_eq!((n.min, n.p95), (1.0, 95.0));
    }
}

use super::*;

/// Expected round time of a fixed schedule (every round `gamma` tokens, truncated at the
/// horizon) by brute force over acceptance outcomes, for cross-checking the DP.
fn fixed(h: usize, gm: usize, c: &impl RoundCosts, a: &[f64]) -> f64 {
    fn go(g: usize, h: usize, gm: usize, c: &impl RoundCosts, a: &[f64]) -> f64 {
        if g >= h {
            return 0.0;
        }
        let n = gm.min(h - g);
        if n == 0 {
            return c.cost(g == 1, 0).unwrap() + go(g + 1, h, gm, c, a);
        }
        let mut t = c.cost(g == 1, n).unwrap();
        let mut reach = 1.0;
        for k in 0..n {
            t += reach * (1.0 - a[g + k]) * go(g + k + 1, h, gm, c, a);
            reach *= a[g + k];
        }
        t + reach * go(g + n + 1, h, gm, c, a)
    }
    go(1, h, gm, c, a)
}

/// A synthetic target: AR step `d`, a γ-chain round `s0 + s1·γ + draft·γ`, the first round
/// `sync` more.
fn synthetic(d: f64, s0: f64, s1: f64, draft: f64, sync: f64) -> impl RoundCosts {
    move |first: bool, g: usize| {
        Some(if g == 0 {
            d
        } else {
            s0 + s1 * g as f64 + draft * g as f64 + if first { sync } else { 0.0 }
        })
    }
}

#[test]
fn the_plan_is_the_argmin_over_fixed_chains_and_never_slower_than_ar() {
    let h = 7;
    for &(acc, draft) in &[(0.95, 0.05), (0.8, 0.1), (0.5, 0.2), (0.2, 0.3), (0.0, 0.1)] {
        let a = vec![acc; h + 1];
        let c = synthetic(1.0, 1.0, 0.15, draft, 0.2);
        let p = plan(h, 6, &c, &a);
        let ar = fixed(h, 0, &c, &a);
        assert!((p.autoregressive - ar).abs() < 1e-9);
        assert!(p.expected <= ar + 1e-12, "{acc}: {} > AR {ar}", p.expected);
        // The DP (per-position choice) is at least as good as every fixed chain.
        for gm in 1..=6 {
            let f = fixed(h, gm, &c, &a);
            assert!(
                p.expected <= f + 1e-9,
                "{acc}: plan {} > chain{gm} {f}",
                p.expected
            );
        }
        // And it is exactly the cost of the schedule it returns.
        let replay = replay(h, &p.gamma, &c, &a);
        assert!((replay - p.expected).abs() < 1e-9);
    }
}

fn replay(h: usize, gamma: &[usize], c: &impl RoundCosts, a: &[f64]) -> f64 {
    fn go(g: usize, h: usize, ar: bool, gamma: &[usize], c: &impl RoundCosts, a: &[f64]) -> f64 {
        if g >= h {
            return 0.0;
        }
        let n = if ar { 0 } else { gamma[g].min(h - g) };
        if n == 0 {
            return c.cost(g == 1, 0).unwrap() + go(g + 1, h, true, gamma, c, a);
        }
        let mut t = c.cost(g == 1, n).unwrap();
        let mut reach = 1.0;
        for k in 0..n {
            t += reach * (1.0 - a[g + k]) * go(g + k + 1, h, false, gamma, c, a);
            reach *= a[g + k];
        }
        t + reach * go(g + n + 1, h, false, gamma, c, a)
    }
    go(1, h, false, gamma, c, a)
}

#[test]
fn expensive_drafting_or_no_acceptance_falls_back_to_ar() {
    let h = 7;
    // Nothing is ever accepted: every drafted round is pure overhead.
    let p = plan(h, 4, &synthetic(1.0, 1.0, 0.1, 0.1, 0.0), &vec![0.0; h]);
    assert!(p.gamma.iter().all(|&g| g == 0), "{:?}", p.gamma);
    assert_eq!(p.expected, p.autoregressive);
    // Perfect acceptance, but a draft step costs as much as a target step.
    let p = plan(h, 4, &synthetic(1.0, 1.0, 0.0, 1.0, 0.0), &vec![1.0; h]);
    assert!(p.gamma.iter().all(|&g| g == 0), "{:?}", p.gamma);
}

#[test]
fn cheap_drafting_and_high_acceptance_choose_long_chains() {
    let h = 7;
    let p = plan(h, 6, &synthetic(1.0, 1.0, 0.02, 0.02, 0.0), &vec![0.99; h]);
    // Five drafts and the bonus token finish the action in one round.
    assert_eq!(p.gamma[1], 5, "{:?}", p.gamma);
    assert!(p.expected < 0.5 * p.autoregressive);
}

#[test]
fn unmeasured_candidates_are_skipped() {
    let h = 7;
    let c = |_: bool, g: usize| {
        if g == 2 {
            None
        } else {
            Some(1.0 + 0.05 * g as f64)
        }
    };
    let p = plan(h, 3, &c, &vec![0.9; h]);
    assert!(p.gamma.iter().all(|&g| g != 2), "{:?}", p.gamma);
    // Nothing measured at all: AR by default (infinite costs everywhere).
    let none = |_: bool, _: usize| None;
    let p = plan(h, 3, &none, &vec![0.9; h]);
    assert!(p.gamma.iter().all(|&g| g == 0));
}

/// A round of `t` seconds: half drafting, half the target pass (all target pass for AR).
fn sample(decided: usize, first: bool, drafted: usize, accepted: usize, t: f64) -> RoundSample {
    let draft = if drafted == 0 { 0.0 } else { 0.5 * t };
    RoundSample {
        decided,
        first,
        drafted,
        accepted,
        draft,
        score: t - draft,
        rest: 0.0,
    }
}

#[test]
fn calibration_cycles_then_lossless_replans_and_relaxed_freezes() {
    let h = 7;
    for lossless in [true, false] {
        let cfg = AutoShapeConfig {
            max_gamma: 3,
            calibration: 8,
            lossless,
        };
        let mut s = AutoShape::new(cfg, h);
        let mut seen = vec![];
        for _ in 0..8 {
            s.begin_action();
            seen.push(s.gamma(1));
            // Cheap drafts that are always accepted.
            for g in 0..=3 {
                for first in [true, false] {
                    let t = if g == 0 { 1.0 } else { 1.0 + 0.05 * g as f64 };
                    s.observe(sample(1, first, g, g, t));
                }
            }
        }
        assert_eq!(seen, vec![0, 1, 2, 3, 0, 1, 2, 3]);
        assert!(s.calibrated());
        s.begin_action();
        assert!(s.gamma(1) >= 1);
        let chosen = s.gamma(1);
        // Now drafting gets expensive: lossless re-plans, relaxed keeps its frozen plan.
        for _ in 0..WINDOW {
            for g in 1..=3 {
                for first in [true, false] {
                    s.observe(sample(1, first, g, 0, 50.0));
                }
            }
        }
        s.begin_action();
        if lossless {
            assert_eq!(s.gamma(1), 0);
            assert!(s.frozen_plan().is_none());
        } else {
            assert_eq!(s.gamma(1), chosen);
            assert!(s.frozen_plan().is_some());
        }
        // Later actions: lossless explores every EXPLORE_EVERY-th action (the plan is AR
        // now, the exploration cycle starts at 0 and moves on), relaxed never does.
        let mut later = vec![];
        for _ in 0..3 * EXPLORE_EVERY {
            s.begin_action();
            later.push(s.gamma(1));
        }
        let drafted = later.iter().filter(|&&g| g > 0).count();
        if lossless {
            assert_eq!(drafted, 2, "{later:?}");
        } else {
            assert!(later.iter().all(|&g| g == chosen), "{later:?}");
        }
    }
}

#[test]
fn acceptance_counts_reached_cells_and_costs_need_samples() {
    let mut s = AutoShape::new(
        AutoShapeConfig {
            max_gamma: 3,
            calibration: 0,
            lossless: true,
        },
        7,
    );
    // Round at g = 2 drafting 3, one accepted: (position 2, depth 1) accepted, (3, 2)
    // reached and rejected, (4, 3) not reached.
    s.observe(sample(2, false, 3, 1, 1.0));
    let a = s.acceptance();
    assert!((a.by_position[2] - 2.0 / 3.0).abs() < 1e-12);
    assert!((a.by_position[3] - 1.0 / 3.0).abs() < 1e-12);
    assert!((a.by_position[4] - 0.5).abs() < 1e-12);
    let p2 = 2.0 / 3.0;
    assert!((a.accept(2, 1) - (1.0 + SHRINK * p2) / (1.0 + SHRINK)).abs() < 1e-12);
    assert!((a.accept(4, 3) - 0.5).abs() < 1e-12);
    // Costs are candidates only after MIN_SAMPLES; non-finite times are ignored.
    assert_eq!(s.cost(false, 3), None);
    for _ in 1..MIN_SAMPLES {
        s.observe(sample(2, false, 3, 1, 1.0));
    }
    s.observe(sample(2, false, 3, 1, f64::NAN));
    assert_eq!(s.cost(false, 3), Some(1.0));
    assert_eq!(s.cost(true, 3), None);
}

#[test]
fn the_measured_cost_is_a_low_quantile() {
    let mut s = AutoShape::new(
        AutoShapeConfig {
            max_gamma: 1,
            calibration: 0,
            lossless: true,
        },
        7,
    );
    // Preemption adds large outliers; the estimate stays at the undisturbed cost.
    for t in [1.0, 1.0, 1.0, 9.0, 1.0, 30.0, 1.0, 50.0] {
        s.observe(sample(1, false, 0, 0, t));
    }
    assert_eq!(s.cost(false, 0), Some(1.0));
}

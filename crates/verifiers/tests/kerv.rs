//! KERV property tests (spec `docs/specs/verifiers.md` §2(e)) and numeric Kalman-filter tests.

use proptest::prelude::*;
use wasd_spec_loop::test_support::{
    check_action_against, test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{
    ActionOutput, Eagle2Config, ImageView, NoWorldBias, Observation, Policy, RoundMode,
    TokenSource, Verifier,
};
use wasd_verifiers::{
    KalmanConfig, Kerv, KervConfig, KfAlignment, KfCadence, KinematicThreshold, Rho, ScalarKalman,
    ScheduleThreshold, ThresholdPolicy,
};

const VOCAB_BASE: u32 = 512;
const H: usize = 7;

fn target(seed: u64, smooth: u32) -> SyntheticTarget {
    let mut t = SyntheticTarget::new(seed, VOCAB_BASE);
    t.f.eos_one_in = 0;
    t.f.max_step = smooth;
    t
}

fn shapes() -> Vec<DraftShape> {
    vec![
        DraftShape::Chain(1),
        DraftShape::Chain(3),
        DraftShape::Chain(6),
        DraftShape::Tree(Eagle2Config::default()),
        DraftShape::Tree(Eagle2Config {
            total_tokens: 12,
            depth: 2,
            top_k: 3,
        }),
    ]
}

fn behaviors(seed: u64) -> Vec<DraftBehavior> {
    vec![
        DraftBehavior::Perfect,
        DraftBehavior::OffBy(2),
        DraftBehavior::OffBy(9),
        DraftBehavior::Random(seed),
        DraftBehavior::Adversarial(4),
    ]
}

/// Runs an episode of `steps` actions (one observation per step) and returns every output.
fn episode<V: Verifier>(
    t: &SyntheticTarget,
    b: DraftBehavior,
    s: DraftShape,
    verifier: V,
    img: u64,
    steps: usize,
    mut after_step: impl FnMut(&V, &ActionOutput, usize),
) -> Vec<ActionOutput> {
    let drafter = SyntheticDrafter::new(t, b, s);
    let mut policy = Policy::new(
        t.clone(),
        Some(drafter),
        verifier,
        NoWorldBias,
        Box::new(t.codec()),
    )
    .unwrap();
    policy.reset_episode();
    let mut outs = Vec::new();
    for step in 0..steps {
        let pixels = test_image(img.wrapping_add(step as u64 / 3), 4, 4);
        let obs = Observation {
            image: ImageView::new(4, 4, 3, &pixels).unwrap(),
            instruction: "put the bowl on the plate",
            step,
            proprio: &[],
        };
        let out = policy.act(&obs).unwrap();
        after_step(policy.verifier(), &out, step);
        outs.push(out);
    }
    outs
}

fn obs_pixels(img: u64, step: usize) -> Vec<u8> {
    test_image(img.wrapping_add(step as u64 / 3), 4, 4)
}

fn no_kf(r: f64) -> KervConfig {
    KervConfig {
        cadence: KfCadence::Never,
        threshold: ThresholdPolicy::Constant { r },
        ..KervConfig::paper()
    }
}

fn same_without_times(a: &ActionOutput, b: &ActionOutput) -> bool {
    let (mut sa, mut sb) = (a.stats.clone(), b.stats.clone());
    sa.times = Default::default();
    sb.times = Default::default();
    a.tokens == b.tokens && a.sources == b.sources && a.action == b.action && sa == sb
}

/// The KF prediction for each position from the actions before `upto` (AC = `window`).
fn kf_predictions(
    outs: &[ActionOutput],
    upto: usize,
    window: usize,
    cfg: KalmanConfig,
) -> Vec<Option<u32>> {
    let kf = ScalarKalman::new(cfg);
    let from = upto.saturating_sub(window);
    (0..H)
        .map(|p| {
            let h: Vec<u32> = outs[from..upto].iter().map(|o| o.tokens[p]).collect();
            kf.predict_token(&h)
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    /// §2(e)1: with the KF disabled and a constant threshold, KERV equals Spec-VLA(rho = r)
    /// step for step (tokens, provenance and statistics).
    #[test]
    fn kerv_without_kf_and_constant_threshold_equals_rho(
        seed in any::<u64>(), img in any::<u64>(), r in 0u32..20, smooth in 0u32..5,
    ) {
        let t = target(seed, smooth);
        for b in behaviors(seed) {
            for s in shapes() {
                let k = episode(&t, b, s, Kerv::new(no_kf(r as f64)), img, 6, |_, _, _| {});
                let rho = episode(&t, b, s, Rho::new(r as f64), img, 6, |_, _, _| {});
                for (step, (a, c)) in k.iter().zip(&rho).enumerate() {
                    prop_assert!(same_without_times(a, c), "{:?} {:?} step {}", b, s, step);
                }
            }
        }
    }

    /// §2(e)2: r_t stays in [r_min, r_max] under the kinematic rule, whatever happens.
    #[test]
    fn kinematic_threshold_stays_in_bounds(
        seed in any::<u64>(), img in any::<u64>(), lo in 0.0f64..10.0, span in 0.0f64..10.0,
        kappa in 0.0f64..0.3,
    ) {
        let t = target(seed, 3);
        let cfg = KervConfig {
            threshold: ThresholdPolicy::Kinematic(KinematicThreshold {
                r_min: lo, r_max: lo + span, r_start: lo + span, kappa_hi: kappa, kappa_lo: kappa / 2.0,
                ..KinematicThreshold::default()
            }),
            ..KervConfig::paper()
        };
        for b in [DraftBehavior::OffBy(3), DraftBehavior::Random(seed)] {
            episode(&t, b, DraftShape::Chain(6), Kerv::new(cfg.clone()), img, 12, |v, _, _| {
                assert!(v.threshold() >= lo && v.threshold() <= lo + span, "{}", v.threshold());
            });
        }
    }

    /// §2(e)2: the schedule is non-increasing in t, with r(0) = r_start and r(T) = r_min.
    #[test]
    fn schedule_is_monotone_with_exact_ends(
        start in 3.0f64..30.0, min in 0.0f64..3.0, horizon in 1.0f64..1000.0, t in 0usize..2000,
    ) {
        let s = ScheduleThreshold { r_start: start, r_min: min, horizon };
        prop_assert!((s.at(0) - start).abs() < 1e-9);
        let at_t = ScheduleThreshold { horizon: horizon.round().max(1.0), ..s };
        prop_assert!((at_t.at(at_t.horizon as usize) - min).abs() < 1e-9);
        prop_assert!(s.at(t + 1) <= s.at(t));
        prop_assert!(s.at(t) >= min && s.at(t) <= start);
    }

    /// §2(e)3: KF basics on token histories.
    #[test]
    fn kalman_filter_basics(
        h in prop::collection::vec(256u32..512, 1..12), c in 256u32..512, b in 0u32..1000,
        q in 0.01f64..10.0, r in 0.0001f64..10.0, p0 in 0.0f64..100.0,
    ) {
        let kf = ScalarKalman::new(KalmanConfig { q, r, p0 });
        // constant history
        prop_assert_eq!(kf.predict_token(&vec![c; h.len()]), Some(c));
        // convex combination
        let x = kf.predict(h.iter().map(|&v| v as f64)).unwrap();
        let (lo, hi) = (*h.iter().min().unwrap() as f64, *h.iter().max().unwrap() as f64);
        prop_assert!(x >= lo - 1e-9 && x <= hi + 1e-9);
        // shift equivariance
        let xs = kf.predict(h.iter().map(|&v| (v + b) as f64)).unwrap();
        prop_assert!((xs - x - b as f64).abs() < 1e-6);
        // defaults: zero-order hold
        prop_assert_eq!(ScalarKalman::default().predict_token(&h), Some(*h.last().unwrap()));
        // clamped into the history's (action-token) range
        let t = kf.predict_token(&h).unwrap();
        prop_assert!(t as f64 >= lo && t as f64 <= hi);
    }

    /// §2(e)4 and 5: compensation invariants (DoF-aligned), cadence and committed tokens.
    #[test]
    fn compensation_invariants(
        seed in any::<u64>(), img in any::<u64>(), r in 0u32..12, smooth in 0u32..4,
        q in 0.01f64..5.0, rr in 0.001f64..5.0,
    ) {
        let t = target(seed, smooth);
        let kalman = KalmanConfig { q, r: rr, p0: 10.0 };
        let cfg = KervConfig {
            threshold: ThresholdPolicy::Constant { r: r as f64 },
            kalman,
            ..KervConfig::paper()
        };
        for b in behaviors(seed) {
            for s in shapes() {
                let mut compensated = Vec::new();
                let outs = episode(&t, b, s, Kerv::new(cfg.clone()), img, 14, |v, _, _| {
                    compensated.push(v.compensated_last_step());
                });
                for (step, out) in outs.iter().enumerate() {
                    prop_assert_eq!(out.tokens.len(), H);
                    let pixels = obs_pixels(img, step);
                    let obs = Observation { image: ImageView::new(4, 4, 3, &pixels).unwrap(),
                        instruction: "put the bowl on the plate", step, proprio: &[] };
                    // verified tokens within r of the target's; filled ones exempt
                    if let Err(e) = check_action_against(&t.f, &t.codec(), &obs, &out.tokens, &out.sources, r as f64) {
                        return Err(TestCaseError::fail(format!("{b:?} {s:?} step {step}: {e}")));
                    }
                    if compensated[step] {
                        prop_assert_eq!(out.stats.target_passes, 2, "one verification after prefill");
                        prop_assert_eq!(out.stats.modes.last(), Some(&RoundMode::Filled));
                        let first_fill = out.sources.iter().position(|&x| x == TokenSource::Filled).unwrap();
                        prop_assert!(out.sources[first_fill..].iter().all(|&x| x == TokenSource::Filled));
                        prop_assert!(out.sources[..first_fill].iter().all(|&x| x != TokenSource::Filled));
                        prop_assert_eq!(out.stats.filled_tokens as usize, H - first_fill);
                        let kf = kf_predictions(&outs, step, 10, kalman);
                        prop_assert_eq!(
                            out.tokens[first_fill..].iter().map(|&x| Some(x)).collect::<Vec<_>>(),
                            kf[first_fill..].to_vec()
                        );
                    } else {
                        prop_assert!(out.sources.iter().all(|&x| x != TokenSource::Filled));
                        prop_assert!(!out.stats.modes.contains(&RoundMode::Filled));
                    }
                }
                if b == DraftBehavior::OffBy(9) && r < 9 && s == DraftShape::Chain(6) {
                    prop_assert!(compensated.iter().any(|&c| c), "compensations happen");
                }
                // paper cadence: at most one compensation in any 5 consecutive steps
                for w in compensated.windows(5) {
                    prop_assert!(w.iter().filter(|&&c| c).count() <= 1);
                }
            }
        }
    }

    /// The released code's cadence compensates only at steps with (t + 1) % 4 == 0, and its
    /// misaligned fill is `accepted ⊕ kf[g+L−1..]` with the root dropped.
    #[test]
    fn released_code_mode_reproduces_the_shift(seed in any::<u64>(), img in any::<u64>(), r in 0u32..8) {
        let t = target(seed, 2);
        let cfg = KervConfig {
            threshold: ThresholdPolicy::Constant { r: r as f64 },
            ..KervConfig::released_code()
        };
        for b in [DraftBehavior::OffBy(5), DraftBehavior::Random(seed), DraftBehavior::Perfect] {
            let mut comp = Vec::new();
            let outs = episode(&t, b, DraftShape::Chain(6), Kerv::new(cfg.clone()), img, 12, |v, _, _| {
                comp.push(v.compensated_last_step());
            });
            for (step, out) in outs.iter().enumerate() {
                if comp[step] {
                    prop_assert_eq!((step + 1) % 4, 0);
                    prop_assert!(out.sources.iter().all(|&x| x == TokenSource::Filled));
                    prop_assert_eq!(out.stats.target_passes, 2);
                    let accepted = out.stats.accepted_per_round[0] as usize;
                    // whole-history KF (window 0)
                    let kf = kf_predictions(&outs, step, usize::MAX, cfg.kalman);
                    prop_assert_eq!(
                        out.tokens[accepted..].iter().map(|&x| Some(x)).collect::<Vec<_>>(),
                        kf[accepted..].to_vec()
                    );
                }
            }
        }
    }
}

#[test]
fn kalman_matches_hand_computed_sequences() {
    // Q = R = P0 = 1 on [100, 110]:
    //   z=100: P⁻=2, K=2/3, x=100, P=2/3
    //   z=110: P⁻=5/3, K=5/8, x=100 + 10·5/8 = 106.25
    let kf = ScalarKalman::new(KalmanConfig {
        q: 1.0,
        r: 1.0,
        p0: 1.0,
    });
    assert!((kf.predict([100.0, 110.0]).unwrap() - 106.25).abs() < 1e-12);
    assert_eq!(kf.predict_token(&[100, 110]), Some(106));
    // Q = 0.5, R = 2, P0 = 1 on [0, 10, 20]:
    //   z=0:  P⁻=3/2,    K=3/7,     x=0,           P=6/7
    //   z=10: P⁻=19/14,  K=19/47,   x=190/47,      P=38/47
    //   z=20: P⁻=123/94, K=123/311, x=151340/14617 ≈ 10.3537
    let kf = ScalarKalman::new(KalmanConfig {
        q: 0.5,
        r: 2.0,
        p0: 1.0,
    });
    assert!((kf.predict([0.0, 10.0, 20.0]).unwrap() - 151_340.0 / 14_617.0).abs() < 1e-12);
    assert_eq!(kf.predict_token(&[0, 10, 20]), Some(10));
    // Defaults on the spec's DoF-0 history example: a zero-order hold.
    let h = [31869, 31884, 31872, 31891, 31902, 31926];
    let x = ScalarKalman::default()
        .predict(h.iter().map(|&v| v as f64))
        .unwrap();
    assert!((x - 31926.0).abs() < 0.5 && x < 31926.0);
    assert_eq!(ScalarKalman::default().predict_token(&h), Some(31926));
    assert_eq!(kf.predict([]), None);
}

#[test]
fn empty_history_falls_back_to_speculative_decoding() {
    // Step 0 is KF-eligible but has no history: the action is plain Spec-VLA.
    let t = target(7, 2);
    let cfg = KervConfig {
        threshold: ThresholdPolicy::Constant { r: 3.0 },
        ..KervConfig::paper()
    };
    let k = episode(
        &t,
        DraftBehavior::OffBy(8),
        DraftShape::Chain(6),
        Kerv::new(cfg),
        1,
        1,
        |v, _, _| {
            assert!(!v.compensated_last_step());
        },
    );
    let r = episode(
        &t,
        DraftBehavior::OffBy(8),
        DraftShape::Chain(6),
        Rho::new(3.0),
        1,
        1,
        |_, _, _| {},
    );
    assert!(same_without_times(&k[0], &r[0]));
}

#[test]
fn paper_cadence_compensates_then_cools_down() {
    // Drafts always off by 8 with r = 3: every first verification has a token error, so the
    // paper cadence compensates at steps 1 (first with history), 6, 11.
    let t = target(11, 0);
    let cfg = KervConfig {
        threshold: ThresholdPolicy::Constant { r: 3.0 },
        ..KervConfig::paper()
    };
    let mut comp = Vec::new();
    episode(
        &t,
        DraftBehavior::OffBy(8),
        DraftShape::Chain(6),
        Kerv::new(cfg),
        3,
        12,
        |v, _, _| {
            comp.push(v.compensated_last_step());
        },
    );
    let steps: Vec<usize> = comp
        .iter()
        .enumerate()
        .filter(|(_, &c)| c)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(steps, vec![1, 6, 11]);
}

#[test]
fn config_defaults_are_the_spec_defaults() {
    let c = KervConfig::paper();
    assert_eq!(c.history_window, 10);
    assert_eq!((c.kalman.q, c.kalman.r, c.kalman.p0), (1.0, 1e-3, 10.0));
    assert_eq!(c.cadence, KfCadence::AfterCooldown { cooldown: 4 });
    assert_eq!(c.alignment, KfAlignment::DofAligned);
    let ThresholdPolicy::Kinematic(k) = &c.threshold else {
        panic!("kinematic by default")
    };
    assert_eq!((k.r_min, k.r_max), (5.0, 15.0));
    let s = ScheduleThreshold::default();
    assert_eq!((s.r_start, s.r_min), (15.0, 3.0));
}

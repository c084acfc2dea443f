//! KERV and HeiSD in the conformance matrix: every drafter behaviour × shape, multi-step
//! episodes, structural invariants of every action and its statistics; and the loop's handling
//! of `Tail::Rewrite`.

use proptest::prelude::*;
use wasd_spec_loop::test_support::{
    test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{
    ActionOutput, NoWorldBias, Policy, RoundMode, SpecError, Tail, TokenSource, Verdict, Verifier,
    VerifyInput,
};
use wasd_tests::{behaviors, observation, shapes, VOCAB_BASE};
use wasd_verifiers::{HeiSd, Kerv, KervConfig};

fn check(out: &ActionOutput, rewrite_allowed: bool) -> Result<(), TestCaseError> {
    let s = &out.stats;
    prop_assert_eq!(out.tokens.len(), 7);
    prop_assert_eq!(out.sources.len(), 7);
    prop_assert_eq!(s.target_passes, 1 + s.rounds - s.skipped_rounds);
    prop_assert_eq!(s.modes.len(), s.rounds as usize);
    prop_assert_eq!(s.accepted_per_round.len(), s.rounds as usize);
    let by_position: u32 = s.accepted_per_position.iter().sum();
    prop_assert_eq!(by_position, s.accepted_tokens());
    let filled = out
        .sources
        .iter()
        .filter(|&&x| x == TokenSource::Filled)
        .count() as u32;
    prop_assert_eq!(filled, s.filled_tokens);
    let drafts = out
        .sources
        .iter()
        .filter(|&&x| x == TokenSource::Draft)
        .count() as u32;
    if filled == 7 {
        prop_assert!(
            rewrite_allowed,
            "only the released-code mode rewrites the action"
        );
    } else {
        prop_assert_eq!(drafts, s.accepted_tokens());
    }
    prop_assert_eq!(filled > 0, s.modes.contains(&RoundMode::Filled));
    if filled > 0 {
        prop_assert_eq!(
            s.modes.last(),
            Some(&RoundMode::Filled),
            "a fill ends the action"
        );
    }
    Ok(())
}

fn episode<V: Verifier>(
    t: &SyntheticTarget,
    b: DraftBehavior,
    s: DraftShape,
    v: V,
    img: u64,
) -> Vec<ActionOutput> {
    let d = SyntheticDrafter::new(t, b, s);
    let mut p = Policy::new(t.clone(), Some(d), v, NoWorldBias, Box::new(t.codec())).unwrap();
    p.reset_episode();
    (0..9)
        .map(|step| {
            let px = test_image(img ^ step as u64, 4, 4);
            p.act(&observation(&px, "pick up the bowl", step)).unwrap()
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn kerv_actions_are_well_formed(seed in any::<u64>(), img in any::<u64>(), smooth in 0u32..4) {
        let mut t = SyntheticTarget::new(seed, VOCAB_BASE);
        t.f.max_step = smooth;
        for cfg in [KervConfig::paper(), KervConfig::released_code()] {
            let rewrite = cfg.alignment == wasd_verifiers::KfAlignment::ReleasedCode;
            for b in behaviors(seed) {
                for s in shapes() {
                    for out in episode(&t, b, s, Kerv::new(cfg.clone()), img) {
                        check(&out, rewrite)?;
                    }
                }
            }
        }
    }

    /// With a draft model (no retrieval) HeiSD verifies token by token with drafter_rho = 0:
    /// it reproduces autoregressive greedy decoding.
    #[test]
    fn heisd_drafter_mode_is_exact(seed in any::<u64>(), img in any::<u64>()) {
        let t = SyntheticTarget::new(seed, VOCAB_BASE);
        for b in behaviors(seed) {
            for s in shapes() {
                for (step, out) in episode(&t, b, s, HeiSd::default(), img).iter().enumerate() {
                    check(out, false)?;
                    let px = test_image(img ^ step as u64, 4, 4);
                    prop_assert_eq!(&out.tokens, &t.greedy_action(&observation(&px, "pick up the bowl", step), 7));
                    prop_assert!(out.stats.modes.iter().all(|m| *m == RoundMode::Drafter));
                }
            }
        }
    }
}

/// A verifier that rewrites the action with `len` tokens.
struct Rewriter(usize);

impl Verifier for Rewriter {
    fn name(&self) -> &str {
        "rewriter"
    }
    fn verify(&mut self, _input: &VerifyInput<'_>) -> Verdict {
        Verdict {
            path: 0,
            accepted: 0,
            tail: Tail::Rewrite(vec![300; self.0]),
        }
    }
}

#[test]
fn the_loop_validates_and_applies_rewrites() {
    let t = SyntheticTarget::new(1, VOCAB_BASE);
    let px = test_image(2, 4, 4);
    let obs = observation(&px, "pick", 0);
    let run = |n| {
        let d = SyntheticDrafter::new(&t, DraftBehavior::OffBy(1), DraftShape::Chain(3));
        Policy::new(
            t.clone(),
            Some(d),
            Rewriter(n),
            NoWorldBias,
            Box::new(t.codec()),
        )
        .unwrap()
        .act(&obs)
    };
    let out = run(7).unwrap();
    assert_eq!(out.tokens, vec![300; 7]);
    assert!(out.sources.iter().all(|&s| s == TokenSource::Filled));
    assert_eq!(out.stats.filled_tokens, 7);
    assert_eq!(out.stats.modes, vec![RoundMode::Filled]);
    assert!(matches!(run(6), Err(SpecError::InvalidVerdict { .. })));
    assert!(matches!(run(8), Err(SpecError::InvalidVerdict { .. })));
}

//! Prefill drafting (the episode's previous action scored in the prefill pass) against
//! deterministic synthetic targets: exact verification reproduces AR greedy token for token for
//! every drafter behaviour and shape that decodes the rest of the action; a relaxed verifier
//! keeps every accepted token within rho of the target's; the bookkeeping adds up.

use proptest::prelude::*;
use wasd_spec_loop::test_support::{
    check_action_against, test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{
    ActionOutput, NoWorldBias, Observation, Policy, RoundMode, TokenSource, Verifier,
};
use wasd_tests::{behaviors, observation, shapes, VOCAB_BASE};
use wasd_verifiers::{Exact, Rho};

fn target(seed: u64, max_step: u32) -> SyntheticTarget {
    let mut t = SyntheticTarget::new(seed, VOCAB_BASE);
    t.f.max_step = max_step;
    t
}

/// One episode through one policy with prefill drafting on (no reset between actions).
fn episode(
    t: &SyntheticTarget,
    drafter: Option<(DraftBehavior, DraftShape)>,
    verifier: impl Verifier,
    tolerance: f64,
    frames: &[Observation<'_>],
) -> Vec<ActionOutput> {
    let drafter = drafter.map(|(b, s)| SyntheticDrafter::new(t, b, s));
    let mut policy = Policy::new(
        t.clone(),
        drafter,
        verifier,
        NoWorldBias,
        Box::new(t.codec()),
    )
    .unwrap();
    policy.set_prefill_draft(Some(tolerance)).unwrap();
    assert!(policy.has_episode_state());
    frames.iter().map(|o| policy.act(o).unwrap()).collect()
}

/// Statistics that must add up with a prefill-draft round (which shares the prefill's pass).
fn check_bookkeeping(out: &ActionOutput, first_of_episode: bool) -> Result<(), TestCaseError> {
    let s = &out.stats;
    let drafted_in_prefill = s.modes.first() == Some(&RoundMode::PrefillDraft);
    prop_assert!(!(drafted_in_prefill && first_of_episode));
    prop_assert_eq!(
        s.target_passes,
        1 + s.rounds - s.skipped_rounds - u32::from(drafted_in_prefill)
    );
    let drafts = out
        .sources
        .iter()
        .filter(|&&x| x == TokenSource::Draft)
        .count();
    prop_assert_eq!(drafts as u32, s.accepted_tokens());
    prop_assert_eq!(s.accepted_per_round.len(), s.modes.len());
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// Exact verification over prefill drafts reproduces AR greedy decoding, with no drafter
    /// and with every drafter behaviour and shape; an observation repeated from the previous
    /// step is decided in the prefill pass alone.
    #[test]
    fn exact_prefill_drafts_reproduce_ar_greedy(
        seed in any::<u64>(), smooth in 0u32..4,
        picks in proptest::collection::vec((0usize..3, 0usize..2), 2..9),
    ) {
        let t = target(seed, smooth);
        let images: Vec<Vec<u8>> = (0..3).map(|i| test_image(seed ^ i, 4, 4)).collect();
        let frames: Vec<Observation<'_>> = picks
            .iter()
            .map(|&(i, step)| observation(&images[i], "pick up the bowl", step))
            .collect();
        let ar: Vec<Vec<u32>> = frames.iter().map(|o| t.greedy_action(o, 7)).collect();
        let mut drafters: Vec<Option<(DraftBehavior, DraftShape)>> = vec![None];
        for b in behaviors(seed).into_iter().take(3) {
            for s in shapes().into_iter().step_by(2) {
                drafters.push(Some((b, s)));
            }
        }
        for d in drafters {
            let outs = episode(&t, d, Exact, 0.0, &frames);
            for (k, out) in outs.iter().enumerate() {
                prop_assert_eq!(&out.tokens, &ar[k], "{:?} action {}", d, k);
                check_bookkeeping(out, k == 0)?;
                let drafted = out.stats.modes.first() == Some(&RoundMode::PrefillDraft);
                if drafted && picks[k] == picks[k - 1] {
                    prop_assert_eq!(out.stats.target_passes, 1, "{:?} repeated frame {}", d, k);
                }
                if k == 1 {
                    prop_assert!(drafted, "the second action always drafts");
                }
            }
        }
    }

    /// A relaxed verifier over prefill drafts commits only tokens within rho of the target's
    /// reference at their position (the target's own tokens elsewhere).
    #[test]
    fn relaxed_prefill_drafts_stay_within_rho(
        seed in any::<u64>(), rho in 0u32..20, smooth in 1u32..12,
        picks in proptest::collection::vec((0usize..3, 0usize..3), 2..9),
    ) {
        let t = target(seed, smooth);
        let codec = t.codec();
        let images: Vec<Vec<u8>> = (0..3).map(|i| test_image(seed ^ i, 4, 4)).collect();
        let frames: Vec<Observation<'_>> = picks
            .iter()
            .map(|&(i, step)| observation(&images[i], "open the drawer", step))
            .collect();
        for d in [None, Some((DraftBehavior::OffBy(3), DraftShape::Chain(2)))] {
            let outs = episode(&t, d, Rho::new(rho as f64), rho as f64, &frames);
            for (k, out) in outs.iter().enumerate() {
                check_action_against(&t.f, &codec, &frames[k], &out.tokens, &out.sources, rho as f64)
                    .map_err(TestCaseError::fail)?;
                check_bookkeeping(out, k == 0)?;
            }
        }
    }
}

/// A verifier that cannot judge prefill drafts (KERV's history, HeiSD's groups) is refused.
#[test]
fn prefill_drafting_refuses_verifiers_that_cannot_judge_it() {
    let t = target(7, 0);
    let mut policy = Policy::new(
        t.clone(),
        None::<SyntheticDrafter>,
        wasd_verifiers::Kerv::new(Default::default()),
        NoWorldBias,
        Box::new(t.codec()),
    )
    .unwrap();
    let err = policy.set_prefill_draft(Some(0.0)).unwrap_err().to_string();
    assert!(err.contains("exact, rho"), "{err}");
    assert!(!policy.prefill_draft());
}

/// Drafts that keep failing rest prefill drafting (plain prefill and AR steps, so a stream of
/// useless drafts costs what AR costs) except for a probe every 8th action; drafts that pay
/// again resume it. Exact verification keeps every action AR's throughout.
#[test]
fn failing_drafts_rest_prefill_drafting_and_probes_resume_it() {
    let t = target(11, 0);
    let images: Vec<Vec<u8>> = (0..40).map(|i| test_image(1000 + i, 4, 4)).collect();
    // 24 frames that all differ (drafts fail), then 16 repeats of one frame (drafts pay).
    let mut frames: Vec<Observation<'_>> = (0..24)
        .map(|i| observation(&images[i], "pick up the bowl", 0))
        .collect();
    frames.extend((0..16).map(|_| observation(&images[30], "pick up the bowl", 0)));
    let outs = episode(&t, None, Exact, 0.0, &frames);
    let drafted: Vec<bool> = outs
        .iter()
        .map(|o| o.stats.modes.first() == Some(&RoundMode::PrefillDraft))
        .collect();
    for (k, out) in outs.iter().enumerate() {
        assert_eq!(out.tokens, t.greedy_action(&frames[k], 7), "action {k}");
    }
    let rested = drafted[1..24].iter().filter(|&&d| !d).count();
    assert!(
        rested >= 12,
        "{rested} of 23 failing actions rested: {drafted:?}"
    );
    assert!(
        drafted[1..24].iter().filter(|&&d| d).count() >= 3,
        "probes: {drafted:?}"
    );
    assert!(drafted[32..].iter().all(|&d| d), "resumed: {drafted:?}");
    assert!(outs[32..].iter().all(|o| o.stats.target_passes == 1));
}

//! HeiSD end to end through the loop (spec `docs/specs/verifiers.md` §3(e)): verify-skip and its
//! statistics, the hybrid drafter's modes and boundary, the retrieval drafter's tree, and the
//! retrieval store. The single-step acceptance rules are in `heisd.rs`.

use proptest::prelude::*;
use wasd_spec_loop::test_support::{
    context_seed, test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{
    ActionCodec, ActionOutput, ImageView, NoWorldBias, Observation, OpenVlaCodec, Policy, Proposal,
    ProposalSource, RoundMode, TokenSource, Verifier, VerifyContext,
};
use wasd_verifiers::kinematics::{mean_radius, path_length};
use wasd_verifiers::{
    Aggregator, DraftMode, FusedMetricConfig, HeiSd, HeiSdConfig, Hit, HybridConfig, HybridDrafter,
    KeySource, NormRange, RetrievalConfig, RetrievalDrafter, RetrievalStore, SkipFeature,
    VerifySkipConfig,
};

const VOCAB_BASE: u32 = 512;
const H: usize = 7;

fn codec() -> OpenVlaCodec {
    OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap()
}

// ---------------------------------------------------------------------------------------------
// End to end through the loop: verify-skip, statistics, hybrid modes.

fn target(seed: u64) -> SyntheticTarget {
    let mut t = SyntheticTarget::new(seed, VOCAB_BASE);
    t.f.eos_one_in = 0;
    t.f.max_step = 3;
    t
}

fn obs(pixels: &[u8], step: usize) -> Observation<'_> {
    Observation {
        image: ImageView::new(4, 4, 3, pixels).unwrap(),
        instruction: "open the drawer",
        step,
        proprio: &[],
    }
}

/// A store keyed by the synthetic target's patches (first 8 bytes of the image) holding each
/// observation's greedy action, every token shifted by `offset` bins.
fn store_for(t: &SyntheticTarget, images: &[Vec<u8>], offset: i32) -> RetrievalStore {
    let mut s = RetrievalStore::new(8, 7, 1, 0).unwrap();
    for (i, px) in images.iter().enumerate() {
        let o = obs(px, i);
        let key: Vec<f32> = px.iter().take(8).map(|&b| b as f32 + 1.0).collect();
        let toks: Vec<u32> = t
            .greedy_action(&o, 7)
            .iter()
            .map(|&x| (x as i32 + offset).clamp(256, 511) as u32)
            .collect();
        s.push(&key, &toks, &toks, None).unwrap();
    }
    s
}

fn retrieval_cfg(skip_feature: SkipFeature) -> RetrievalConfig {
    RetrievalConfig {
        key: KeySource::Flatten,
        skip_feature,
        ..RetrievalConfig::default()
    }
}

fn images(seed: u64, n: usize) -> Vec<Vec<u8>> {
    (0..n)
        .map(|i| test_image(seed.wrapping_add(i as u64), 4, 4))
        .collect()
}

fn run<D: wasd_spec_loop::Drafter>(
    t: &SyntheticTarget,
    drafter: D,
    v: HeiSd,
    o: &Observation<'_>,
) -> ActionOutput {
    let mut p = Policy::new(
        t.clone(),
        Some(drafter),
        v,
        NoWorldBias,
        Box::new(t.codec()),
    )
    .unwrap();
    p.act(o).unwrap()
}

// The key is `pixels + 1`, the patches are `pixels`: nearly parallel, similarity ≈ 1.
fn key_obs(px: &[u8]) -> Vec<f32> {
    px.iter().take(8).map(|&b| b as f32).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// §3(e)6: S_c ≥ T_skip commits the top-1 retrieved tokens exactly without a target pass,
    /// and is counted as a skipped round.
    #[test]
    fn verify_skip_commits_top1_without_a_target_pass(seed in any::<u64>(), img in any::<u64>(), offset in -30i32..30, which in 0usize..6) {
        let t = target(seed);
        let imgs = images(img, 6);
        let store = store_for(&t, &imgs, offset);
        let o = obs(&imgs[which], which);
        let drafter = RetrievalDrafter::new(store.clone(), retrieval_cfg(SkipFeature::Key));
        let skip = HeiSdConfig { skip: VerifySkipConfig { threshold: 0.0, ..VerifySkipConfig::default() }, ..HeiSdConfig::default() };
        let out = run(&t, drafter.clone(), HeiSd::new(skip), &o);
        // top-1 by cosine (not necessarily `which`, but a stored action)
        let mut hits: Vec<Hit> = Vec::new();
        store.top_k(&key_obs(&imgs[which]), 1, &mut hits).unwrap();
        let top = store.entry(hits[0].index).unwrap().tokens;
        prop_assert_eq!(&out.tokens[1..], &top[1..]);
        prop_assert_eq!(out.tokens[0], t.greedy_action(&o, 7)[0], "DoF 0 is the target's prefill token");
        prop_assert_eq!(out.stats.target_passes, 1);
        prop_assert_eq!(out.stats.skipped_rounds, 1);
        prop_assert_eq!(&out.stats.modes, &vec![RoundMode::Skipped]);
        prop_assert_eq!(out.stats.rounds, 1);

        // S_c < T_skip: sequence acceptance invariants hold for every committed draft token.
        let noskip = HeiSdConfig { skip: VerifySkipConfig { threshold: 1.01, ..VerifySkipConfig::default() }, ..HeiSdConfig::default() };
        let out = run(&t, drafter, HeiSd::new(noskip), &o);
        prop_assert_eq!(out.stats.skipped_rounds, 0);
        prop_assert_eq!(out.stats.target_passes, 1 + out.stats.rounds);
        prop_assert!(out.stats.modes.iter().all(|m| *m == RoundMode::Retrieval));
        check_sequence_invariants(&t, &o, &out)?;
    }

    /// Hybrid drafter: retrieval for the first round in retrieval mode, the drafter afterwards;
    /// modes are reported per round.
    #[test]
    fn hybrid_modes_are_reported_per_round(seed in any::<u64>(), img in any::<u64>(), offset in -30i32..30) {
        let t = target(seed);
        let imgs = images(img, 4);
        let store = store_for(&t, &imgs, offset);
        let o = obs(&imgs[1], 1);
        let inner = SyntheticDrafter::new(&t, DraftBehavior::OffBy(1), DraftShape::Chain(3));
        let mut hybrid = HybridDrafter::new(
            RetrievalDrafter::new(store, retrieval_cfg(SkipFeature::Key)), inner, HybridConfig::default());
        let noskip = HeiSdConfig { skip: VerifySkipConfig { enabled: false, ..VerifySkipConfig::default() }, ..HeiSdConfig::default() };
        hybrid.force_mode(Some(DraftMode::Retrieval));
        let out = run(&t, hybrid.clone(), HeiSd::new(noskip.clone()), &o);
        prop_assert_eq!(out.stats.modes[0], RoundMode::Retrieval);
        prop_assert!(out.stats.modes[1..].iter().all(|m| *m == RoundMode::Drafter));
        prop_assert_eq!(out.stats.drafter_calls, out.stats.rounds);
        prop_assert_eq!(out.stats.target_passes, 1 + out.stats.rounds);
        hybrid.force_mode(Some(DraftMode::Drafter));
        let out = run(&t, hybrid, HeiSd::new(noskip), &o);
        prop_assert!(out.stats.modes.iter().all(|m| *m == RoundMode::Drafter));
        // Drafter mode with rho = 0 is exact: the AR greedy action.
        prop_assert_eq!(out.tokens, t.greedy_action(&o, 7));
    }
}

fn check_sequence_invariants(
    t: &SyntheticTarget,
    o: &Observation<'_>,
    out: &ActionOutput,
) -> Result<(), TestCaseError> {
    let ctx = context_seed(o);
    let codec = t.codec();
    let groups = wasd_verifiers::heisd::default_groups();
    let mut sums = [0.0f64; 3];
    for k in 0..H {
        let r = t.f.reference(ctx, &out.tokens[..k]);
        match out.sources[k] {
            TokenSource::Target => prop_assert_eq!(out.tokens[k], r),
            TokenSource::Draft => {
                let d = codec.distance(&out.tokens[..k], out.tokens[k], r).unwrap();
                let gi = groups
                    .iter()
                    .position(|g| g.start <= k && k < g.end)
                    .unwrap();
                if groups[gi].exact {
                    prop_assert_eq!(d, 0.0);
                }
                prop_assert!(d <= 15.0);
                sums[gi] += d;
                prop_assert!(sums[gi] <= 30.0);
            }
            TokenSource::Filled => prop_assert!(false, "no fills in HeiSD"),
        }
    }
    Ok(())
}

#[test]
fn hybrid_boundary_follows_the_trajectory() {
    let t = target(3);
    let imgs = images(5, 2);
    let store = store_for(&t, &imgs, 0);
    let inner = SyntheticDrafter::new(&t, DraftBehavior::Perfect, DraftShape::Chain(3));
    let mut h = HybridDrafter::new(
        RetrievalDrafter::new(store, retrieval_cfg(SkipFeature::Key)),
        inner,
        HybridConfig::default(),
    );
    use wasd_spec_loop::Drafter;
    // Fewer than w points: drafter.
    for i in 0..14 {
        h.observe_position([0.02 * i as f64, 0.0, 0.1]);
    }
    h.reset();
    assert_eq!(h.mode(), DraftMode::Drafter);
    assert!(h.last_metric().is_none());
    // A straight fast segment: retrieval.
    h.observe_position([0.02 * 14.0, 0.0, 0.1]);
    h.reset();
    assert_eq!(h.mode(), DraftMode::Retrieval);
    // A tight slow circle: drafter.
    for i in 0..15 {
        let a = 0.1 * i as f64;
        h.observe_position([0.01 * a.cos(), 0.01 * a.sin(), 0.1]);
    }
    h.reset();
    assert_eq!(h.mode(), DraftMode::Drafter);
    // Integrated deltas (the documented fallback) of a straight fast motion: retrieval.
    h.reset_episode();
    for _ in 0..15 {
        h.observe_action(&[0.03, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }
    h.reset();
    assert_eq!(h.mode(), DraftMode::Retrieval);
}

#[test]
fn window_statistics_describe_the_windows_the_boundary_sees() {
    use wasd_verifiers::{window_statistics, FusedMetricConfig};
    let circle = |r: f64, step: f64| -> Vec<[f64; 3]> {
        (0..40)
            .map(|i| {
                let a = step * i as f64;
                [r * a.cos(), r * a.sin(), 0.2]
            })
            .collect()
    };
    // A tight slow circle, a wide faster one, a straight fast line, a point at rest, and a
    // trajectory shorter than the window.
    let tight = circle(0.02, 0.1);
    let wide = circle(0.2, 0.05);
    let line: Vec<[f64; 3]> = (0..20).map(|i| [0.02 * i as f64, 0.0, 0.0]).collect();
    let rest = vec![[0.3, 0.1, 0.0]; 16];
    let short = vec![[0.0; 3]; 14];
    let trajectories = vec![tight, wide, line, rest, short];
    let st = window_statistics(&trajectories, 15);
    assert_eq!(st.windows, 26 + 26 + 6 + 2);
    assert_eq!((st.collinear, st.stationary), (6, 2));
    let r = st.radius.unwrap();
    assert!(
        (r.min - 0.02).abs() < 1e-9 && (r.p95 - 0.2).abs() < 1e-9,
        "{r:?}"
    );
    // Path lengths: 0 at rest, the line's 14 x 0.02 is the 95th percentile (rank 57 of 60).
    let p = st.path.unwrap();
    assert!(p.min == 0.0 && (p.p95 - 0.28).abs() < 1e-9, "{p:?}");
    // Under those statistics the boundary sends the tight circle to the drafter, the wide
    // circle and the line to retrieval.
    let cfg = FusedMetricConfig {
        radius: r,
        path: p,
        ..FusedMetricConfig::default()
    };
    let f = cfg.values(&trajectories);
    assert_eq!(f.len(), st.windows);
    assert!(f[..26].iter().all(|&x| x < cfg.tau), "{:?}", &f[..26]);
    assert!(f[26..58].iter().all(|&x| x >= cfg.tau), "{:?}", &f[26..58]);
    assert!(window_statistics(&[], 15).radius.is_none());
}

/// Inside a policy, the hybrid boundary gets the executed actions from the loop
/// (`Drafter::end_action`) without the caller feeding positions.
#[test]
fn hybrid_tracks_executed_actions_inside_a_policy() {
    let t = target(9);
    let imgs = images(2, 2);
    let store = store_for(&t, &imgs, 0);
    let inner = SyntheticDrafter::new(&t, DraftBehavior::Perfect, DraftShape::Chain(3));
    let h = HybridDrafter::new(
        RetrievalDrafter::new(store, retrieval_cfg(SkipFeature::Key)),
        inner,
        HybridConfig::default(),
    );
    let mut p = Policy::new(
        t.clone(),
        Some(h),
        HeiSd::new(HeiSdConfig::default()),
        NoWorldBias,
        Box::new(t.codec()),
    )
    .unwrap();
    for step in 0..16 {
        let o = obs(&imgs[0], step);
        p.act(&o).unwrap();
    }
    let h = p.drafter().unwrap();
    assert!(
        h.last_metric().is_some(),
        "a full window of executed actions was observed"
    );
}

#[test]
fn fused_metric_on_straight_circle_and_stationary_windows() {
    let cfg = FusedMetricConfig::default();
    // Straight segment, 2 cm per step: collinear (R = ∞ → 1), D = 0.28 m (→ 1): F = 1.
    let straight: Vec<[f64; 3]> = (0..15)
        .map(|i| [0.02 * i as f64, 0.01 * i as f64, 0.0])
        .collect();
    let m = cfg.evaluate(&straight).unwrap();
    assert!(m.radius.is_infinite());
    assert!((m.path_length - 14.0 * (0.0005f64).sqrt()).abs() < 1e-12);
    assert_eq!(m.value, 1.0);
    assert!(cfg.selects_retrieval(&m));
    // Tight circle, r = 1 cm, 0.1 rad per step: R = 0.01, D = 14 · 2r·sin(0.05).
    let circle: Vec<[f64; 3]> = (0..15)
        .map(|i| {
            let a = 0.1 * i as f64;
            [0.3 + 0.01 * a.cos(), 0.01 * a.sin(), 0.2]
        })
        .collect();
    let m = cfg.evaluate(&circle).unwrap();
    assert!((m.radius - 0.01).abs() < 1e-9, "{}", m.radius);
    let d = 14.0 * 2.0 * 0.01 * (0.05f64).sin();
    assert!((m.path_length - d).abs() < 1e-12);
    let expect = 0.5 * (0.01 / 0.10) + 0.5 * (d / 0.15);
    assert!((m.value - expect).abs() < 1e-9);
    assert!(!cfg.selects_retrieval(&m));
    // Stationary: D = 0 and R treated as R_p95: F = α.
    let still = vec![[0.1, 0.2, 0.3]; 15];
    let m = cfg.evaluate(&still).unwrap();
    assert_eq!(m.path_length, 0.0);
    assert_eq!(m.radius, cfg.radius.p95);
    assert_eq!(m.value, cfg.alpha);
    assert!(mean_radius(&still).is_none());
    assert_eq!(path_length(&still[..1]), 0.0);
    // Per-suite statistics from offline windows.
    let n = NormRange::from_samples(&[0.3, f64::INFINITY, 0.1, 0.2]).unwrap();
    assert_eq!((n.min, n.p95), (0.1, 0.3));
}

#[test]
fn retrieval_tree_is_sequence_level_with_top1_first() {
    let mut s = RetrievalStore::new(2, 7, 0, 0).unwrap();
    let a = [300, 301, 302, 310, 311, 312, 256];
    let b = [300, 401, 402, 410, 411, 412, 511];
    s.push(&[1.0, 0.0], &a, &[], None).unwrap();
    s.push(&[0.9, 0.1], &b, &[], None).unwrap();
    let mut d = RetrievalDrafter::new(
        s,
        RetrievalConfig {
            key: KeySource::Explicit,
            top_k: 2,
            ..RetrievalConfig::default()
        },
    );
    d.set_key(&[1.0, 0.0]);
    let px = test_image(1, 4, 4);
    let o = obs(&px, 0);
    let patches = wasd_spec_loop::PatchEmbeddings::default();
    let committed = [300u32];
    let ctx = wasd_spec_loop::DraftContext {
        root: 300,
        committed: &committed,
        max_depth: 6,
        hidden: None,
        observation: &o,
        patches: &patches,
        round: 0,
    };
    let mut out = Proposal::new(300);
    use wasd_spec_loop::Drafter;
    d.propose(&ctx, &mut out).unwrap();
    assert_eq!(out.source, ProposalSource::Retrieval);
    assert_eq!(
        out.similarity, None,
        "no stored features, no lm_head similarity"
    );
    let paths: Vec<Vec<u32>> = out
        .tree
        .paths()
        .iter()
        .map(|p| p[1..].iter().map(|&n| out.tree.token(n)).collect())
        .collect();
    // S1 ∈ {a, b} × S2 ∈ {a, b}, gripper from the S2 candidate; path 0 = top-1.
    assert_eq!(
        paths,
        vec![
            vec![301, 302, 310, 311, 312, 256],
            vec![301, 302, 410, 411, 412, 511],
            vec![401, 402, 310, 311, 312, 256],
            vec![401, 402, 410, 411, 412, 511],
        ]
    );
    assert_eq!(d.last_hits()[0].index, 0);
}

#[test]
fn drafter_errors_are_errors_not_panics() {
    // MeanPatch with a key dimension that does not match the patch width.
    let t = target(1);
    let s = RetrievalStore::new(5, 7, 0, 0).unwrap();
    let d = RetrievalDrafter::new(s, RetrievalConfig::default());
    let px = test_image(1, 4, 4);
    let mut p = Policy::new(
        t.clone(),
        Some(d),
        HeiSd::default(),
        NoWorldBias,
        Box::new(t.codec()),
    )
    .unwrap();
    assert!(p.act(&obs(&px, 0)).is_err());
}

#[test]
fn skip_threshold_moves_with_feedback() {
    // The default never skips (1.01, the ceiling): feedback cannot raise it further.
    let mut v = HeiSd::default();
    assert!(v.skip_threshold() > 1.0);
    v.episode_feedback(false);
    assert!((v.skip_threshold() - 1.01).abs() < 1e-6);
    let mut v = HeiSd::new(HeiSdConfig {
        skip: VerifySkipConfig {
            threshold: 0.95,
            ..VerifySkipConfig::default()
        },
        ..HeiSdConfig::default()
    });
    let t0 = v.skip_threshold();
    v.episode_feedback(true);
    assert!((v.skip_threshold() - (t0 - 0.01)).abs() < 1e-6);
    v.episode_feedback(false);
    v.episode_feedback(false);
    assert!((v.skip_threshold() - (t0 + 0.01)).abs() < 1e-6);
    for _ in 0..100 {
        v.episode_feedback(false);
    }
    assert!(v.skip_threshold() <= 1.01);
}

#[test]
fn config_defaults_are_the_spec_defaults() {
    let c = HeiSdConfig::default();
    assert_eq!((c.per_token, c.per_group, c.drafter_rho), (15.0, 30.0, 0.0));
    assert_eq!(c.aggregator, Aggregator::Sum);
    assert_eq!(c.groups.len(), 3);
    assert!(c.groups[2].exact);
    let f = FusedMetricConfig::default();
    assert_eq!((f.window, f.alpha), (15, 0.5));
}

#[test]
fn lm_head_similarity_uses_the_last_prefill_row() {
    let mut s = RetrievalStore::new(2, 7, 0, 3).unwrap();
    s.push(&[1.0, 0.0], &[300; 7], &[], Some(&[1.0, 0.0, 0.0]))
        .unwrap();
    let mut d = RetrievalDrafter::new(
        s,
        RetrievalConfig {
            key: KeySource::Explicit,
            ..RetrievalConfig::default()
        },
    );
    d.set_key(&[1.0, 0.0]);
    let px = test_image(1, 4, 4);
    let o = obs(&px, 0);
    let patches = wasd_spec_loop::PatchEmbeddings::default();
    // two prefill rows; the last one is the lm_head input
    let hidden = [9.0, 9.0, 9.0, 1.0, 1.0, 0.0];
    let tokens = [None, Some(300)];
    let rows = wasd_spec_loop::HiddenRows {
        width: 3,
        hidden: &hidden,
        input_embeds: None,
        tokens: &tokens,
    };
    let committed = [300u32];
    let mut ctx = wasd_spec_loop::DraftContext {
        root: 300,
        committed: &committed,
        max_depth: 6,
        hidden: Some(rows),
        observation: &o,
        patches: &patches,
        round: 0,
    };
    let mut out = Proposal::new(300);
    use wasd_spec_loop::Drafter;
    d.propose(&ctx, &mut out).unwrap();
    let s = out.similarity.unwrap();
    assert!((s - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6, "{s}");
    // Without hidden states there is no similarity, so HeiSD never skips.
    ctx.hidden = None;
    out.reset(300);
    d.propose(&ctx, &mut out).unwrap();
    assert_eq!(out.similarity, None);
    let mut v = HeiSd::new(HeiSdConfig {
        skip: VerifySkipConfig {
            threshold: 0.0,
            ..VerifySkipConfig::default()
        },
        ..HeiSdConfig::default()
    });
    let codec = codec();
    let vctx = VerifyContext {
        committed: &committed,
        horizon: H,
        codec: &codec,
        step: 0,
        round: 0,
    };
    assert!(v.wants_target_pass(&out, &vctx));
}

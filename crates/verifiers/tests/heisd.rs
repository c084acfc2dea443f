//! HeiSD property tests (spec `docs/specs/verifiers.md` §3(e)): sequence-wise acceptance, verify-skip,
//! the fused metric and the hybrid boundary, and the retrieval store.

use proptest::prelude::*;
use wasd_spec_loop::test_support::{
    context_seed, test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{
    ActionCodec, ActionOutput, DraftTree, ImageView, NoWorldBias, Observation, OpenVlaCodec,
    Policy, Proposal, ProposalSource, RoundMode, TokenSource, Verifier, VerifyContext, VerifyInput,
};
use wasd_verifiers::heisd::group_of;
use wasd_verifiers::kinematics::{mean_radius, path_length};
use wasd_verifiers::{
    Aggregator, DraftMode, FusedMetricConfig, HeiSd, HeiSdConfig, Hit, HybridConfig, HybridDrafter,
    KeySource, NormRange, RetrievalConfig, RetrievalDrafter, RetrievalError, RetrievalScope,
    RetrievalStore, SkipFeature, TokenGroup, VerifySkipConfig,
};

const VOCAB_BASE: u32 = 512;
const H: usize = 7;

fn codec() -> OpenVlaCodec {
    OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap()
}

// ---------------------------------------------------------------------------------------------
// Single-step sequence-wise acceptance.

#[derive(Debug, Clone)]
struct Problem {
    tree: DraftTree,
    refs: Vec<u32>,
    committed: Vec<u32>,
}

fn problem() -> impl Strategy<Value = Problem> {
    (
        prop_oneof![Just(1usize), Just(1), Just(2), Just(3), Just(4), Just(6)],
        1usize..5,
        300u32..460,
    )
        .prop_flat_map(|(g, k, base)| {
            let len = H - g;
            (
                Just(g),
                prop::collection::vec(prop::collection::vec(-12i32..12, len), k),
                Just(base),
                prop::collection::vec(
                    prop_oneof![4 => Just(0i32), 2 => -3i32..4, 1 => -20i32..21],
                    64,
                ),
            )
        })
        .prop_map(|(g, cands, base, noise)| {
            let paths: Vec<Vec<u32>> = cands
                .iter()
                .map(|c| c.iter().map(|&d| (base as i32 + d) as u32).collect())
                .collect();
            let root = base;
            let tree = DraftTree::from_paths(root, &paths);
            // Reference after node n: its first child's token plus noise (else arbitrary).
            let refs = (0..tree.len())
                .map(|n| {
                    let child = (n + 1..tree.len()).find(|&c| tree.parent(c) == Some(n));
                    let t = child.map_or(base, |c| tree.token(c)) as i32;
                    (t + noise[n % noise.len()]).clamp(256, 511) as u32
                })
                .collect();
            let mut committed = vec![base; g];
            committed[g - 1] = root;
            Problem {
                tree,
                refs,
                committed,
            }
        })
}

fn verify(v: &mut HeiSd, p: &Problem, source: ProposalSource) -> wasd_spec_loop::Verdict {
    let codec = codec();
    let proposal = Proposal {
        tree: p.tree.clone(),
        logp: vec![],
        source,
        passes: 0,
        similarity: None,
    };
    let input = VerifyInput {
        proposal: &proposal,
        target_next: Some(&p.refs),
        logits: None,
        ctx: VerifyContext {
            committed: &p.committed,
            horizon: H,
            codec: &codec,
            step: 0,
            round: 0,
        },
    };
    v.verify(&input)
}

fn heisd(per_token: f64, per_group: f64, aggregator: Aggregator) -> HeiSd {
    HeiSd::new(HeiSdConfig {
        per_token,
        per_group,
        aggregator,
        ..HeiSdConfig::default()
    })
}

/// Reference: per path, whole groups in order, straight from the spec's pseudocode.
fn reference_lengths(p: &Problem, per_token: f64, per_group: f64, exact: bool) -> Vec<usize> {
    let groups = wasd_verifiers::heisd::default_groups();
    let g = p.committed.len();
    p.tree
        .paths()
        .iter()
        .map(|path| {
            let devs: Vec<f64> = path
                .windows(2)
                .map(|w| (p.tree.token(w[1]) as f64 - p.refs[w[0]] as f64).abs())
                .collect();
            let mut accepted = 0;
            let mut d = 0;
            while d < devs.len() {
                let grp = group_of(&groups, g + d);
                let n = grp.end.min(H) - (g + d);
                if d + n > devs.len() {
                    break;
                }
                let b = &devs[d..d + n];
                let ok = if grp.exact || exact {
                    b.iter().all(|&x| x == 0.0)
                } else {
                    b.iter().all(|&x| x <= per_token) && b.iter().sum::<f64>() <= per_group
                };
                if !ok {
                    break;
                }
                d += n;
                accepted = d;
            }
            accepted
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// The verdict equals the reference: longest whole-group prefix, first path on ties.
    #[test]
    fn sequence_acceptance_matches_the_reference(p in problem(), a in 0u32..20, b in 0u32..40) {
        let mut v = heisd(a as f64, b as f64, Aggregator::Sum);
        let verdict = verify(&mut v, &p, ProposalSource::Retrieval);
        let lens = reference_lengths(&p, a as f64, b as f64, false);
        let best = *lens.iter().max().unwrap();
        prop_assert_eq!(verdict.accepted, best);
        prop_assert_eq!(verdict.path, lens.iter().position(|&l| l == best).unwrap());
    }

    /// §3(e)1 and 2: the gripper must match exactly to reach 7 tokens; acceptance ends at a group
    /// boundary (L ∈ {0, 3, 6, 7} counting the decided tokens of the first group).
    #[test]
    fn gripper_exactness_and_group_granularity(p in problem()) {
        let mut v = HeiSd::default();
        let verdict = verify(&mut v, &p, ProposalSource::Retrieval);
        let g = p.committed.len();
        let end = g + verdict.accepted;
        prop_assert!(verdict.accepted == 0 || [3, 6, 7].contains(&end), "end {}", end);
        if end == H {
            let leaf = p.tree.leaves().nth(verdict.path).unwrap();
            let parent = p.tree.parent(leaf).unwrap();
            prop_assert_eq!(p.tree.token(leaf), p.refs[parent], "gripper exact");
        }
    }

    /// §3(e)3: acceptance is non-decreasing in both thresholds.
    #[test]
    fn acceptance_is_monotone_in_both_thresholds(
        p in problem(), a in 0u32..20, da in 0u32..10, b in 0u32..40, db in 0u32..20,
        agg in prop_oneof![Just(Aggregator::Sum), Just(Aggregator::Mean), Just(Aggregator::L2)],
    ) {
        let lo = verify(&mut heisd(a as f64, b as f64, agg), &p, ProposalSource::Retrieval);
        let hi = verify(&mut heisd((a + da) as f64, (b + db) as f64, agg), &p, ProposalSource::Retrieval);
        prop_assert!(lo.accepted <= hi.accepted);
    }

    /// §3(e)3: both thresholds 0 = exact matching at group granularity (not token-level exact).
    #[test]
    fn zero_thresholds_equal_exact_matching_at_group_granularity(p in problem()) {
        let verdict = verify(&mut heisd(0.0, 0.0, Aggregator::Sum), &p, ProposalSource::Retrieval);
        let lens = reference_lengths(&p, 0.0, 0.0, true);
        prop_assert_eq!(verdict.accepted, *lens.iter().max().unwrap());
        // and group-rounded token-level exact lengths agree
        let groups = wasd_verifiers::heisd::default_groups();
        let g = p.committed.len();
        let rounded: Vec<usize> = p.tree.paths().iter().map(|path| {
            let e = path.windows(2).take_while(|w| p.tree.token(w[1]) == p.refs[w[0]]).count();
            (1..=e).rev().find(|&l| { let pos = g + l - 1; group_of(&groups, pos).end.min(H) == pos + 1 }).unwrap_or(0)
        }).collect();
        prop_assert_eq!(verdict.accepted, *rounded.iter().max().unwrap());
    }

    /// Drafter-mode proposals get token-level Spec-VLA verification with drafter_rho.
    #[test]
    fn drafter_proposals_are_verified_token_by_token(p in problem(), rho in 0u32..10) {
        let mut v = HeiSd::new(HeiSdConfig { drafter_rho: rho as f64, ..HeiSdConfig::default() });
        let a = verify(&mut v, &p, ProposalSource::Drafter);
        let codec = codec();
        let proposal = Proposal { tree: p.tree.clone(), logp: vec![], source: ProposalSource::Drafter, passes: 0, similarity: None };
        let input = VerifyInput { proposal: &proposal, target_next: Some(&p.refs), logits: None,
            ctx: VerifyContext { committed: &p.committed, horizon: H, codec: &codec, step: 0, round: 0 } };
        let b = wasd_verifiers::Rho::new(rho as f64).verify(&input);
        prop_assert_eq!(a, b);
    }

    /// §3(e)5: F ∈ [0, 1], non-decreasing in R and D, α = 1 ignores D.
    #[test]
    fn fused_metric_is_bounded_and_monotone(
        alpha in 0.0f64..=1.0, r in 0.0f64..0.3, dr in 0.0f64..0.1, d in 0.0f64..0.3, dd in 0.0f64..0.1,
    ) {
        let cfg = FusedMetricConfig { alpha, ..FusedMetricConfig::default() };
        let f = cfg.fuse(r, d);
        prop_assert!((0.0..=1.0).contains(&f));
        prop_assert!(cfg.fuse(r + dr, d) >= f);
        prop_assert!(cfg.fuse(r, d + dd) >= f);
        prop_assert!(cfg.fuse(f64::INFINITY, d) <= 1.0);
        let one = FusedMetricConfig { alpha: 1.0, ..cfg };
        prop_assert_eq!(one.fuse(r, d), one.fuse(r, d + dd + 1.0));
    }

    /// Exact top-K equals sorting every similarity.
    #[test]
    fn top_k_equals_a_full_sort(
        keys in prop::collection::vec(prop::collection::vec(-1.0f32..1.0, 6), 1..40),
        q in prop::collection::vec(-1.0f32..1.0, 6), k in 1usize..8,
    ) {
        let mut store = RetrievalStore::new(6, 7, 0, 0).unwrap();
        for key in &keys {
            if store.push(key, &[300; 7], &[], None).is_err() {
                prop_assume!(false);
            }
        }
        let mut hits = Vec::new();
        store.top_k(&q, k, &mut hits).unwrap();
        let mut all: Vec<(usize, f32)> = (0..store.len())
            .map(|i| (i, wasd_verifiers::retrieval::cosine(store.entry(i).unwrap().key, &q)))
            .collect();
        all.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        prop_assert_eq!(hits.len(), k.min(store.len()));
        for (h, (_, s)) in hits.iter().zip(&all) {
            prop_assert!((h.similarity - s).abs() < 1e-5);
        }
    }
}

#[test]
fn per_token_cap_binds() {
    let v = HeiSd::default();
    let g = TokenGroup {
        start: 0,
        end: 3,
        exact: false,
    };
    assert!(
        !v.group_ok(&g, &[16.0, 0.0, 0.0]),
        "16 > 15 although the sum is 16 <= 30"
    );
    assert!(v.group_ok(&g, &[15.0, 15.0, 0.0]));
    assert!(!v.group_ok(&g, &[15.0, 15.0, 1.0]), "sum 31 > 30");
    let grip = TokenGroup {
        start: 6,
        end: 7,
        exact: true,
    };
    assert!(!v.group_ok(&grip, &[1.0]));
    assert!(v.group_ok(&grip, &[0.0]));

    // The same through a full verification of group S2 (positions 3..6) after 3 decided
    // tokens: the root is position 2, drafts at 3, 4, 5, 6.
    for (devs, expect) in [
        ([16i32, 0, 0], 0usize),
        ([15, -15, 0], 4), // S2 and the exact gripper
        ([15, 15, 1], 0),
    ] {
        let drafts: Vec<u32> = devs.iter().map(|d| (400 + d) as u32).chain([300]).collect();
        let tree = DraftTree::chain(350, &drafts);
        let refs = vec![400, 400, 400, 300, 301];
        let p = Problem {
            tree,
            refs,
            committed: vec![350, 350, 350],
        };
        let verdict = verify(&mut HeiSd::default(), &p, ProposalSource::Retrieval);
        assert_eq!(verdict.accepted, expect, "{devs:?}");
    }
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
fn store_round_trips_and_rejects_bad_input() {
    let mut s = RetrievalStore::new(3, 7, 2, 4).unwrap();
    for i in 0..5u32 {
        let key = [i as f32 + 1.0, 2.0, -1.0];
        let toks: Vec<u32> = (0..7).map(|k| 256 + i * 7 + k).collect();
        let look: Vec<u32> = (0..14).map(|k| 300 + k).collect();
        s.push(&key, &toks, &look, Some(&[0.5, 0.25, 0.0, -1.0]))
            .unwrap();
    }
    let mut bytes = Vec::new();
    s.write_to(&mut bytes).unwrap();
    assert_eq!(bytes.len(), 36 + 5 * 4 * (3 + 21 + 4));
    let r = RetrievalStore::read_from(bytes.as_slice()).unwrap();
    assert_eq!(r, s);
    assert_eq!(r.entry(2).unwrap().lookahead.len(), 14);
    assert_eq!(
        r.entry(4).unwrap().feature,
        Some(&[0.5, 0.25, 0.0, -1.0][..])
    );
    // Errors, not panics.
    assert!(matches!(
        RetrievalStore::read_from(&b"NOTASTORE..."[..]),
        Err(RetrievalError::BadMagic)
    ));
    assert!(matches!(
        RetrievalStore::read_from(&bytes[..bytes.len() - 3]),
        Err(RetrievalError::Io(_))
    ));
    let mut v3 = bytes.clone();
    v3[8] = 3;
    assert!(matches!(
        RetrievalStore::read_from(v3.as_slice()),
        Err(RetrievalError::UnsupportedVersion(3))
    ));
    assert!(matches!(
        s.push(&[0.0; 3], &[256; 7], &[256; 14], Some(&[0.0; 4])),
        Err(RetrievalError::BadKey { .. })
    ));
    assert!(matches!(
        s.push(&[1.0; 2], &[256; 7], &[256; 14], Some(&[0.0; 4])),
        Err(RetrievalError::Dimension { .. })
    ));
    assert!(matches!(
        s.top_k(&[1.0; 4], 2, &mut Vec::new()),
        Err(RetrievalError::Dimension { .. })
    ));
    assert!(RetrievalStore::new(0, 7, 0, 0).is_err());
}

/// Two task collections whose keys are the same vectors: only the scope tells them apart.
fn two_task_store() -> RetrievalStore {
    let mut s = RetrievalStore::new(2, 7, 1, 0).unwrap();
    assert_eq!(s.add_collection("open the drawer").unwrap(), 0);
    assert_eq!(s.add_collection("close the drawer").unwrap(), 1);
    for (c, base) in [(0usize, 300u32), (1, 400), (0, 320), (1, 420)] {
        let key = if base % 100 == 0 {
            [1.0, 0.0]
        } else {
            [0.0, 1.0]
        };
        let toks: Vec<u32> = (0..7).map(|k| base + k).collect();
        s.push_to(c, &key, &toks, &toks, None).unwrap();
    }
    s
}

#[test]
fn store_collections_round_trip_and_scope_queries() {
    let s = two_task_store();
    assert_eq!(s.collections(), ["open the drawer", "close the drawer"]);
    assert_eq!(
        (s.collection_len(0), s.collection_len(1), s.collection_of(3)),
        (2, 2, Some(1))
    );
    // Names match with ASCII case and surrounding whitespace ignored, nothing looser.
    assert_eq!(s.collection_index("  Close the Drawer\n"), Some(1));
    assert_eq!(s.collection_index("close the drawers"), None);
    let mut bytes = Vec::new();
    s.write_to(&mut bytes).unwrap();
    assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()), 2);
    let names = 4 + (4 + 15) + (4 + 16);
    assert_eq!(bytes.len(), 36 + names + 4 * 4 * (1 + 2 + 14));
    let r = RetrievalStore::read_from(bytes.as_slice()).unwrap();
    assert_eq!(r, s);
    // The same key: all entries tie at 1.0; a scoped query sees only its own collection's.
    let mut hits = Vec::new();
    r.top_k(&[1.0, 0.0], 4, &mut hits).unwrap();
    assert_eq!(
        hits.iter().map(|h| h.index).collect::<Vec<_>>(),
        [0, 1, 2, 3]
    );
    r.top_k_in(&[1.0, 0.0], 4, Some(1), &mut hits).unwrap();
    assert_eq!(hits.iter().map(|h| h.index).collect::<Vec<_>>(), [1, 3]);
    assert_eq!(hits[0].similarity, 1.0);
    assert!(matches!(
        r.top_k_in(&[1.0, 0.0], 4, Some(2), &mut hits),
        Err(RetrievalError::Collection(_))
    ));
    // A store without collections still writes version 1.
    let mut plain = RetrievalStore::new(2, 7, 0, 0).unwrap();
    plain.push(&[1.0, 0.0], &[256; 7], &[], None).unwrap();
    let mut b1 = Vec::new();
    plain.write_to(&mut b1).unwrap();
    assert_eq!(u32::from_le_bytes(b1[8..12].try_into().unwrap()), 1);
}

#[test]
fn store_collection_errors_are_errors_not_panics() {
    let mut s = two_task_store();
    // An entry must name a collection the store has; collections come before entries.
    assert!(matches!(
        s.push(&[1.0, 0.0], &[256; 7], &[256; 7], None),
        Err(RetrievalError::Collection(_))
    ));
    assert!(matches!(
        s.push_to(2, &[1.0, 0.0], &[256; 7], &[256; 7], None),
        Err(RetrievalError::Collection(_))
    ));
    assert!(matches!(
        s.add_collection("lift the cup"),
        Err(RetrievalError::Collection(_))
    ));
    assert_eq!(s.len(), 4, "a refused entry is not half-added");
    assert_eq!(s.collection_len(0) + s.collection_len(1), 4);
    let mut empty = RetrievalStore::new(2, 7, 0, 0).unwrap();
    empty.add_collection("a").unwrap();
    assert!(matches!(
        empty.add_collection(" A "),
        Err(RetrievalError::Collection(_))
    ));
    // Corrupt files: an entry's collection out of range, a zero count, a huge or non-UTF-8 name.
    let mut bytes = Vec::new();
    two_task_store().write_to(&mut bytes).unwrap();
    let first_entry = 36 + 4 + (4 + 15) + (4 + 16);
    let mut bad = bytes.clone();
    bad[first_entry] = 7;
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::Collection(_))
    ));
    let mut bad = bytes.clone();
    bad[36..40].copy_from_slice(&0u32.to_le_bytes());
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::BadHeader(_))
    ));
    let mut bad = bytes.clone();
    bad[40..44].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::BadHeader(_))
    ));
    let mut bad = bytes.clone();
    bad[44] = 0xff;
    assert!(matches!(
        RetrievalStore::read_from(bad.as_slice()),
        Err(RetrievalError::BadHeader(_))
    ));
}

#[test]
fn task_scope_retrieves_from_the_instructions_collection() {
    let px = test_image(1, 4, 4);
    let patches = wasd_spec_loop::PatchEmbeddings::default();
    let committed = [300u32];
    let propose = |d: &mut RetrievalDrafter, instruction: &str| {
        let o = Observation {
            image: ImageView::new(4, 4, 3, &px).unwrap(),
            instruction,
            step: 0,
            proprio: &[],
        };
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
        d.propose(&ctx, &mut out).map(|()| out.tree.token(1))
    };
    let config = |scope| RetrievalConfig {
        key: KeySource::Explicit,
        top_k: 1,
        scope,
        ..RetrievalConfig::default()
    };
    let mut d = RetrievalDrafter::new(two_task_store(), config(RetrievalScope::Task));
    d.set_key(&[1.0, 0.0]);
    // Each instruction drafts its own task's action (token 1 of the top-1 entry), whatever
    // the instruction before it was.
    for (instruction, first) in [
        ("open the drawer", 301),
        ("close the drawer", 401),
        ("Open the drawer ", 301),
    ] {
        assert_eq!(
            propose(&mut d, instruction).unwrap(),
            first,
            "{instruction}"
        );
    }
    let err = propose(&mut d, "stack the blocks").unwrap_err().to_string();
    assert!(
        err.contains("stack the blocks") && err.contains("2 task collections"),
        "{err}"
    );
    // Scope "all" ignores the instruction: the first of the tied entries, task 0's.
    let mut all = RetrievalDrafter::new(two_task_store(), config(RetrievalScope::All));
    all.set_key(&[1.0, 0.0]);
    assert_eq!(propose(&mut all, "close the drawer").unwrap(), 301);
    // Scope "task" on a store without collections says so.
    let mut plain = RetrievalStore::new(2, 7, 0, 0).unwrap();
    plain.push(&[1.0, 0.0], &[300; 7], &[], None).unwrap();
    let mut d = RetrievalDrafter::new(plain, config(RetrievalScope::Task));
    d.set_key(&[1.0, 0.0]);
    let err = propose(&mut d, "open the drawer").unwrap_err().to_string();
    assert!(err.contains("needs a store with task collections"), "{err}");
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

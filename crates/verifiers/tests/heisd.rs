//! HeiSD property tests (spec `docs/specs/verifiers.md` §3(e)): single-step sequence-wise
//! acceptance, the fused metric and top-K. The loop-level tests (verify-skip, hybrid drafter,
//! retrieval store) are in `heisd_loop.rs`.

use proptest::prelude::*;
use wasd_spec_loop::{
    DraftTree, OpenVlaCodec, Proposal, ProposalSource, Verifier, VerifyContext, VerifyInput,
};
use wasd_verifiers::heisd::group_of;
use wasd_verifiers::{
    Aggregator, FusedMetricConfig, HeiSd, HeiSdConfig, RetrievalStore, TokenGroup,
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

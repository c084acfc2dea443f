//! The conformance suite: every drafter × shape × verifier the crates provide, against
//! deterministic synthetic targets. Property tests use proptest; regressions are committed under
//! `proptest-regressions/`.

use proptest::prelude::*;
use wasd_spec_loop::test_support::{
    check_action_against, test_image, DraftBehavior, DraftShape, SyntheticTarget,
};
use wasd_spec_loop::{
    ActionCodec, DraftTree, Eagle2Config, Proposal, ProposalSource, RoundMode, Tail, TokenSource,
    Verifier, VerifyContext, VerifyInput,
};
use wasd_tests::{behaviors, observation, run_one, shapes, VOCAB_BASE};
use wasd_verifiers::{Exact, Rho};

fn target(seed: u64, eos_one_in: u64, max_step: u32) -> SyntheticTarget {
    let mut t = SyntheticTarget::new(seed, VOCAB_BASE);
    t.f.eos_one_in = eos_one_in;
    t.f.max_step = max_step;
    t
}

fn instruction(i: u8) -> &'static str {
    [
        "pick up the bowl",
        "put the cream cheese in the basket",
        "open the drawer",
        "x",
    ][i as usize % 4]
}

/// Structural invariants of every action and its statistics.
fn check_structure(
    out: &wasd_spec_loop::ActionOutput,
    horizon: usize,
) -> Result<(), TestCaseError> {
    let s = &out.stats;
    prop_assert_eq!(out.tokens.len(), horizon, "exactly H tokens");
    prop_assert_eq!(out.sources.len(), horizon);
    prop_assert_eq!(out.action.len(), horizon);
    prop_assert_eq!(
        s.target_passes,
        1 + s.rounds - s.skipped_rounds,
        "passes = prefill + rounds"
    );
    prop_assert_eq!(s.accepted_per_round.len(), s.rounds as usize);
    prop_assert_eq!(s.modes.len(), s.rounds as usize);
    let by_position: u32 = s.accepted_per_position.iter().sum();
    prop_assert_eq!(by_position, s.accepted_tokens());
    let drafts = out
        .sources
        .iter()
        .filter(|&&x| x == TokenSource::Draft)
        .count() as u32;
    prop_assert_eq!(drafts, s.accepted_tokens());
    // Every round commits at least one token: a round either ends with a target correction or
    // completes the action, and a completing round without a correction accepted something.
    let corrections = out
        .sources
        .iter()
        .filter(|&&x| x == TokenSource::Target)
        .count()
        - 1;
    prop_assert!(corrections + 1 >= s.rounds as usize);
    prop_assert!((s.rounds as usize) < horizon);
    for w in s.accepted_per_position.windows(2) {
        prop_assert!(w[0] >= w[1], "a deeper accept implies the shallower one");
    }
    let mal = 1.0 + s.accepted_tokens() as f64 / s.rounds.max(1) as f64;
    if s.rounds > 0 {
        prop_assert!((s.mean_accepted_length() - mal).abs() < 1e-12);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Exact verification reproduces autoregressive greedy decoding token for token, for every
    /// drafter behaviour and shape, chain and tree.
    #[test]
    fn exact_verification_reproduces_ar_greedy(
        seed in any::<u64>(), img in any::<u64>(), instr in any::<u8>(), step in 0usize..50,
        eos in prop_oneof![Just(0u64), Just(16), Just(3)], smooth in 0u32..4,
    ) {
        let t = target(seed, eos, smooth);
        let pixels = test_image(img, 4, 4);
        let obs = observation(&pixels, instruction(instr), step);
        let ar = run_one(&t, None, Exact, &obs).unwrap();
        prop_assert_eq!(&ar.tokens, &t.greedy_action(&obs, 7));
        prop_assert_eq!(ar.stats.target_passes, 7);
        prop_assert!(ar.stats.modes.iter().all(|m| *m == RoundMode::Autoregressive));
        check_structure(&ar, 7)?;
        for b in behaviors(seed) {
            for s in shapes() {
                let sd = run_one(&t, Some((b, s)), Exact, &obs).unwrap();
                prop_assert_eq!(&sd.tokens, &ar.tokens, "{:?} {:?}", b, s);
                prop_assert_eq!(&sd.action, &ar.action);
                check_structure(&sd, 7)?;
                prop_assert_eq!(sd.stats.drafter_calls, sd.stats.rounds);
            }
        }
    }

    /// A perfect drafter with depth >= 6 decodes the whole action in one verification pass.
    #[test]
    fn perfect_drafter_needs_one_verification(seed in any::<u64>(), img in any::<u64>()) {
        let t = target(seed, 16, 0);
        let pixels = test_image(img, 4, 4);
        let obs = observation(&pixels, "pick", 0);
        for s in [DraftShape::Chain(6), DraftShape::Tree(Eagle2Config::default())] {
            let out = run_one(&t, Some((DraftBehavior::Perfect, s)), Exact, &obs).unwrap();
            prop_assert_eq!(out.stats.target_passes, 2);
            prop_assert!((out.stats.mean_accepted_length() - 7.0).abs() < 1e-12
                || out.stats.accepted_per_round[0] == 5);
        }
    }

    /// Every committed draft token is within rho of the target's reference at its position
    /// (exact where either token is not an action token), and every correction is the target's.
    #[test]
    fn committed_tokens_respect_the_tolerance(
        seed in any::<u64>(), img in any::<u64>(), rho in 0u32..30, smooth in 0u32..6,
    ) {
        let t = target(seed, 16, smooth);
        let codec = t.codec();
        let pixels = test_image(img, 4, 4);
        let obs = observation(&pixels, "put the bowl on the plate", 3);
        for b in behaviors(seed).into_iter().chain([DraftBehavior::Adversarial(rho)]) {
            for s in shapes() {
                let out = run_one(&t, Some((b, s)), Rho::new(rho as f64), &obs).unwrap();
                check_structure(&out, 7)?;
                if let Err(e) = check_action_against(&t.f, &codec, &obs, &out.tokens, &out.sources, rho as f64) {
                    return Err(TestCaseError::fail(format!("{b:?} {s:?}: {e}")));
                }
            }
        }
    }

    /// rho = 0 equals exact, end to end and with identical statistics.
    #[test]
    fn rho_zero_equals_exact_end_to_end(seed in any::<u64>(), img in any::<u64>()) {
        let t = target(seed, 8, 2);
        let pixels = test_image(img, 4, 4);
        let obs = observation(&pixels, "open the drawer", 1);
        for b in behaviors(seed) {
            for s in shapes() {
                let a = run_one(&t, Some((b, s)), Exact, &obs).unwrap();
                let r = run_one(&t, Some((b, s)), Rho::new(0.0), &obs).unwrap();
                prop_assert_eq!(&a.tokens, &r.tokens);
                prop_assert_eq!(&a.stats.accepted_per_round, &r.stats.accepted_per_round);
                prop_assert_eq!(a.stats.target_passes, r.stats.target_passes);
            }
        }
    }

    /// A chain expressed as a tree (via `from_paths`) behaves exactly like linear drafting.
    #[test]
    fn chain_shaped_tree_behaves_like_linear_drafting(seed in any::<u64>(), img in any::<u64>(), rho in 0u32..12) {
        let t = target(seed, 16, 3);
        let pixels = test_image(img, 4, 4);
        let obs = observation(&pixels, "stack", 0);
        let cfg_chain = Eagle2Config { total_tokens: 8, depth: 6, top_k: 1 };
        for b in [DraftBehavior::Perfect, DraftBehavior::OffBy(2), DraftBehavior::Random(seed)] {
            let linear = run_one(&t, Some((b, DraftShape::Chain(7))), Rho::new(rho as f64), &obs).unwrap();
            let tree = run_one(&t, Some((b, DraftShape::Tree(cfg_chain))), Rho::new(rho as f64), &obs).unwrap();
            prop_assert_eq!(&linear.tokens, &tree.tokens);
            prop_assert_eq!(&linear.stats.accepted_per_round, &tree.stats.accepted_per_round);
            prop_assert_eq!(linear.stats.target_passes, tree.stats.target_passes);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Single-step verifier properties on arbitrary trees and references.

/// An arbitrary verification problem: a tree, references per node, and `g`.
#[derive(Debug, Clone)]
struct Problem {
    tree: DraftTree,
    refs: Vec<u32>,
    committed: Vec<u32>,
}

fn token() -> impl Strategy<Value = u32> {
    // Mostly action tokens (256..512) with some non-action ids and near-duplicates.
    prop_oneof![8 => 256u32..512, 1 => 0u32..256, 1 => 300u32..304]
}

fn problem() -> impl Strategy<Value = Problem> {
    (
        1usize..7,
        prop::collection::vec((any::<prop::sample::Index>(), token()), 0..40),
        token(),
    )
        .prop_flat_map(|(g, nodes, root)| {
            // Build a depth-ordered tree: each node picks a parent among nodes at the deepest
            // or second-deepest level so far, which keeps depth order.
            let mut tree = DraftTree::new(root);
            for (idx, tok) in nodes {
                let max_d = tree.max_depth();
                let cands: Vec<usize> = (0..tree.len())
                    .filter(|&n| tree.depth(n) + 1 >= max_d)
                    .collect();
                let p = cands[idx.index(cands.len())];
                let _ = tree.push(p, tok);
            }
            tree.truncate_depth(7 - g);
            let n = tree.len();
            (
                Just(tree),
                prop::collection::vec(token(), n),
                prop::collection::vec(256u32..512, g),
            )
        })
        .prop_map(|(tree, refs, mut committed)| {
            let last = committed.len() - 1;
            committed[last] = tree.root();
            Problem {
                tree,
                refs,
                committed,
            }
        })
}

fn verify_with(
    v: &mut dyn Verifier,
    p: &Problem,
    codec: &dyn ActionCodec,
) -> wasd_spec_loop::Verdict {
    let proposal = Proposal {
        tree: p.tree.clone(),
        logp: vec![],
        source: ProposalSource::Drafter,
        passes: 1,
        similarity: None,
    };
    let input = VerifyInput {
        proposal: &proposal,
        target_next: Some(&p.refs),
        logits: None,
        ctx: VerifyContext {
            committed: &p.committed,
            horizon: 7,
            codec,
            step: 0,
            round: 0,
        },
    };
    v.verify(&input)
}

/// Longest accepted prefix of every path under tolerance rho (reference implementation written
/// straight from the spec's pseudocode).
fn spec_lengths(p: &Problem, codec: &dyn ActionCodec, rho: f64) -> Vec<usize> {
    p.tree
        .paths()
        .iter()
        .map(|path| {
            let mut len = 0;
            let mut prefix = p.committed.clone();
            for i in 1..path.len() {
                let d = p.tree.token(path[i]);
                let t = p.refs[path[i - 1]];
                let ok = match codec.distance(&prefix, d, t) {
                    Some(x) => x <= rho,
                    None => d == t,
                };
                if !ok {
                    break;
                }
                len += 1;
                prefix.push(d);
            }
            len
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn rho_matches_the_spec_pseudocode(p in problem(), rho in 0u32..40) {
        let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
        let v = verify_with(&mut Rho::new(rho as f64), &p, &codec);
        let lens = spec_lengths(&p, &codec, rho as f64);
        let best_len = *lens.iter().max().unwrap();
        let best = lens.iter().position(|&l| l == best_len).unwrap();
        prop_assert_eq!(v.path, best, "first longest path wins");
        let g = p.committed.len();
        let l = best_len.min(7 - g);
        prop_assert_eq!(v.accepted, l);
        if g + l >= 7 {
            prop_assert_eq!(v.tail, Tail::Complete);
        } else {
            let leaf = p.tree.leaves().nth(best).unwrap();
            let node = p.tree.ancestor_at_depth(leaf, l);
            prop_assert_eq!(v.tail, Tail::Correction(p.refs[node]));
        }
    }

    #[test]
    fn rho_zero_equals_exact_on_every_tree(p in problem()) {
        let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
        prop_assert_eq!(verify_with(&mut Rho::new(0.0), &p, &codec), verify_with(&mut Exact, &p, &codec));
    }

    #[test]
    fn single_step_acceptance_is_monotone_in_rho(p in problem(), a in 0u32..40, b in 0u32..40) {
        let (lo, hi) = (a.min(b) as f64, a.max(b) as f64);
        let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
        let l_lo = spec_lengths(&p, &codec, lo);
        let l_hi = spec_lengths(&p, &codec, hi);
        for (x, y) in l_lo.iter().zip(&l_hi) {
            prop_assert!(x <= y, "per path");
        }
        let v_lo = verify_with(&mut Rho::new(lo), &p, &codec);
        let v_hi = verify_with(&mut Rho::new(hi), &p, &codec);
        prop_assert!(v_lo.accepted <= v_hi.accepted);
    }

    #[test]
    fn huge_rho_accepts_every_action_draft_where_the_target_wants_an_action(p in problem()) {
        let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
        let lens = spec_lengths(&p, &codec, 255.0);
        for (path, len) in p.tree.paths().iter().zip(lens) {
            let all_action = path.windows(2).all(|w| {
                codec.is_action_token(p.tree.token(w[1])) && codec.is_action_token(p.refs[w[0]])
            });
            if all_action {
                prop_assert_eq!(len, path.len() - 1);
            }
        }
    }

    /// The tree mask is exactly ancestor-or-self, and the additive bias follows it.
    #[test]
    fn tree_mask_is_exactly_ancestor_or_self(p in problem(), past in 0usize..5) {
        let t = &p.tree;
        let m = t.ancestor_mask();
        let mut bias = Vec::new();
        m.fill_additive_bias(past, -1e9, &mut bias);
        let w = past + t.len();
        for q in 0..t.len() {
            let mut path = Vec::new();
            t.path_to(q, &mut path);
            for k in 0..t.len() {
                let expected = path.contains(&k);
                prop_assert_eq!(m.get(q, k), expected);
                prop_assert_eq!(t.is_ancestor_or_self(k, q), expected);
                prop_assert_eq!(bias[q * w + past + k] == 0.0, expected);
            }
            prop_assert!(bias[q * w..q * w + past].iter().all(|&x| x == 0.0));
        }
        // Depths are path lengths, and the tree is depth ordered.
        for n in 1..t.len() {
            prop_assert_eq!(t.depth(n), t.depth(t.parent(n).unwrap()) + 1);
            prop_assert!(t.depth(n) >= t.depth(n - 1));
        }
        // Paths end at leaves, one per leaf.
        prop_assert_eq!(t.paths().len(), t.num_leaves());
    }

    /// `from_paths` keeps exactly the prefixes of the given paths.
    #[test]
    fn from_paths_keeps_every_prefix(paths in prop::collection::vec(prop::collection::vec(0u32..6, 0..5), 0..8)) {
        let t = DraftTree::from_paths(99, &paths);
        let mut got: Vec<Vec<u32>> = (0..t.len()).map(|n| {
            let mut p = Vec::new();
            t.path_to(n, &mut p);
            p[1..].iter().map(|&i| t.token(i)).collect()
        }).collect();
        got.sort();
        let mut want: Vec<Vec<u32>> = paths.iter().flat_map(|p| (0..=p.len()).map(|i| p[..i].to_vec())).collect();
        want.push(Vec::new());
        want.sort();
        want.dedup();
        prop_assert_eq!(got, want);
    }
}

/// Spec §1(e).5: among equal-length winning paths the first in leaf order is chosen.
#[test]
fn ties_go_to_the_first_path() {
    let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
    // root 300 with two children 301 and 305, both accepted under rho = 5 against ref 303.
    let tree = DraftTree::from_parents(&[300, 301, 305], &[None, Some(0), Some(0)]).unwrap();
    let p = Problem {
        tree,
        refs: vec![303, 400, 401],
        committed: vec![300],
    };
    let v = verify_with(&mut Rho::new(5.0), &p, &codec);
    assert_eq!((v.path, v.accepted, v.tail), (0, 1, Tail::Correction(400)));
    let tree = DraftTree::from_parents(&[300, 305, 301], &[None, Some(0), Some(0)]).unwrap();
    let p = Problem {
        tree,
        refs: vec![303, 401, 400],
        committed: vec![300],
    };
    let v = verify_with(&mut Rho::new(5.0), &p, &codec);
    assert_eq!((v.path, v.accepted, v.tail), (0, 1, Tail::Correction(401)));
}

/// A non-action reference (EOS) rejects every action draft, whatever rho.
#[test]
fn non_action_references_need_exact_matches() {
    let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
    let p = Problem {
        tree: DraftTree::chain(300, &[256, 2]),
        refs: vec![2, 2, 300],
        committed: vec![300],
    };
    let v = verify_with(&mut Rho::new(255.0), &p, &codec);
    assert_eq!((v.accepted, v.tail), (0, Tail::Correction(2)));
}

/// The hard stop: a path longer than the action allows is capped and completes the action.
#[test]
fn acceptance_is_capped_at_the_horizon() {
    let codec = wasd_spec_loop::OpenVlaCodec::new(VOCAB_BASE, 256, 7).unwrap();
    let p = Problem {
        tree: DraftTree::chain(300, &[301, 302, 303]),
        refs: vec![301, 302, 303, 304],
        committed: vec![1, 2, 3, 4, 5, 300],
    };
    let v = verify_with(&mut Exact, &p, &codec);
    assert_eq!((v.accepted, v.tail), (1, Tail::Complete));
}

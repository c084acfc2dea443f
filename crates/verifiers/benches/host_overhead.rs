//! Host overhead of the speculative loop: verifier + tree bookkeeping + loop per 7-token action
//! with a 50-node EAGLE-2 tree, against no-op models (so only the host side is measured).
//!
//! `cargo bench -p wasd-verifiers --bench host_overhead`
//!
//! Goal: under 50 µs per action. The per-round figure is printed before the measurements
//! (rounds per action is fixed by the no-op models).

// criterion's macros generate undocumented items.
#![allow(missing_docs)]

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use wasd_spec_loop::test_support::{test_image, NoOpDrafter, NoOpTarget};
use wasd_spec_loop::{
    DraftTree, Eagle2Config, ImageView, NoDrafter, NoWorldBias, Observation, OpenVlaCodec, Policy,
    Proposal, ProposalSource, Verifier, VerifyContext, VerifyInput,
};
use wasd_verifiers::{Exact, Rho};

fn bench(c: &mut Criterion) {
    let codec = OpenVlaCodec::openvla_7b();
    let pixels = test_image(1, 4, 4);
    let obs = Observation {
        image: ImageView::new(4, 4, 3, &pixels).unwrap(),
        instruction: "pick up the black bowl",
        step: 0,
        proprio: &[],
    };
    let tree_cfg = Eagle2Config::default();

    let mut group = c.benchmark_group("per_action");
    for (name, disagree) in [
        ("rho10_tree50_2rounds", 4usize),
        ("rho10_tree50_3rounds", 2),
    ] {
        let mut policy = Policy::new(
            NoOpTarget::new(&codec, disagree),
            Some(NoOpDrafter::new(tree_cfg)),
            Rho::new(10.0),
            NoWorldBias,
            Box::new(codec.clone()),
        )
        .unwrap();
        let probe = policy.act(&obs).unwrap();
        println!(
            "{name}: {} rounds/action, {} draft nodes/action, accepted length {:.2}",
            probe.stats.rounds,
            probe.stats.draft_tokens,
            probe.stats.mean_accepted_length()
        );
        group.bench_function(name, |b| b.iter(|| black_box(policy.act(&obs).unwrap())));
    }
    let mut exact = Policy::new(
        NoOpTarget::new(&codec, 4),
        Some(NoOpDrafter::new(tree_cfg)),
        Exact,
        NoWorldBias,
        Box::new(codec.clone()),
    )
    .unwrap();
    group.bench_function("exact_tree50", |b| {
        b.iter(|| black_box(exact.act(&obs).unwrap()))
    });
    let mut ar = Policy::new(
        NoOpTarget::new(&codec, 4),
        None::<NoDrafter>,
        Exact,
        NoWorldBias,
        Box::new(codec.clone()),
    )
    .unwrap();
    group.bench_function("autoregressive_6_steps", |b| {
        b.iter(|| black_box(ar.act(&obs).unwrap()))
    });
    group.finish();

    // Per-round pieces.
    let mut group = c.benchmark_group("per_round");
    let mut drafter = NoOpDrafter::new(tree_cfg);
    let mut proposal = Proposal::new(31800);
    group.bench_function("eagle2_build_50", |b| {
        b.iter(|| {
            proposal.reset(31800);
            let ctx = wasd_spec_loop::DraftContext {
                root: 31800,
                committed: &[31800],
                max_depth: 6,
                hidden: None,
                observation: &obs,
                patches: &Default::default(),
                round: 0,
            };
            wasd_spec_loop::Drafter::propose(&mut drafter, &ctx, &mut proposal).unwrap();
            black_box(proposal.tree.len())
        })
    });
    let tree: DraftTree = proposal.tree.clone();
    let refs: Vec<u32> = tree.tokens().iter().map(|t| t + 1).collect();
    let prop = Proposal {
        tree,
        logp: vec![],
        source: ProposalSource::Drafter,
        passes: 5,
        similarity: None,
    };
    let committed = [31800u32];
    let input = VerifyInput {
        proposal: &prop,
        target_next: Some(&refs),
        logits: None,
        ctx: VerifyContext {
            committed: &committed,
            horizon: 7,
            codec: &codec,
            step: 0,
            round: 0,
        },
    };
    let mut rho = Rho::new(10.0);
    group.bench_function("rho_verify_50", |b| {
        b.iter(|| black_box(rho.verify(&input)))
    });
    group.bench_function("ancestor_mask_50", |b| {
        b.iter(|| black_box(prop.tree.ancestor_mask()))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

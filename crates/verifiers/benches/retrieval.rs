//! Retrieval latency (exact top-K cosine at 10k and 100k entries) and the per-round cost of
//! every verifier on a fixed round.
//!
//! `cargo bench -p wasd-verifiers --bench retrieval`
//!
//! HeiSD reports 5.13 ms per Qdrant (HNSW) lookup over 4352-d keys; the exact scan here is
//! linear in `entries × key_dim`, so the 1024-d figures scale by ≈ 4.25 for 4352-d keys.

// criterion's macros generate undocumented items.
#![allow(missing_docs)]

use std::time::Duration;

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use wasd_spec_loop::test_support::splitmix64;
use wasd_spec_loop::{
    DraftContext, DraftTree, Drafter, ImageView, Observation, OpenVlaCodec, PatchEmbeddings,
    Proposal, ProposalSource, Verifier, VerifyContext, VerifyInput,
};
use wasd_verifiers::{
    Exact, HeiSd, HeiSdConfig, Kerv, KervConfig, KeySource, RetrievalConfig, RetrievalDrafter,
    RetrievalStore, Rho, ThresholdPolicy, VerifySkipConfig,
};

fn random_store(n: usize, dim: usize, seed: u64) -> RetrievalStore {
    let mut s = RetrievalStore::new(dim, 7, 3, 0).unwrap();
    let mut rng = seed;
    let mut key = vec![0.0f32; dim];
    let mut toks = [0u32; 7];
    let mut look = [0u32; 21];
    for _ in 0..n {
        for k in key.iter_mut() {
            *k = (splitmix64(&mut rng) % 2001) as f32 / 1000.0 - 1.0;
        }
        for t in toks.iter_mut().chain(look.iter_mut()) {
            *t = 31_744 + (splitmix64(&mut rng) % 256) as u32;
        }
        s.push(&key, &toks, &look, None).unwrap();
    }
    s
}

fn retrieval(c: &mut Criterion) {
    let dim = 1024;
    let mut group = c.benchmark_group("retrieval_top4_1024d");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3));
    let query: Vec<f32> = (0..dim).map(|i| ((i * 37) % 101) as f32 - 50.0).collect();
    for n in [10_000usize, 100_000] {
        let store = random_store(n, dim, 7);
        let mut hits = Vec::new();
        group.bench_with_input(BenchmarkId::from_parameter(n), &store, |b, s| {
            b.iter(|| {
                s.top_k(black_box(&query), 4, &mut hits).unwrap();
                black_box(hits.len())
            })
        });
    }
    group.finish();
}

/// One fixed round: root + a retrieval-like tree (4 candidates) or a 6-deep chain.
fn verifiers(c: &mut Criterion) {
    let codec = OpenVlaCodec::openvla_7b();
    let committed = [31_800u32];
    let ctx = VerifyContext {
        committed: &committed,
        horizon: 7,
        codec: &codec,
        step: 5,
        round: 0,
    };
    // Candidates: four 6-token continuations around 31 800.
    let paths: Vec<Vec<u32>> = (0..4)
        .map(|k| (0..6).map(|d| 31_790 + 4 * k + d).collect())
        .collect();
    let tree = DraftTree::from_paths(31_800, &paths);
    let refs: Vec<u32> = (0..tree.len())
        .map(|n| tree.token(n).saturating_add(3).min(31_999))
        .collect();
    let mut proposal = Proposal {
        tree,
        logp: vec![],
        source: ProposalSource::Drafter,
        passes: 1,
        similarity: Some(0.5),
    };
    let mut group = c.benchmark_group("verify_round");
    group
        .sample_size(30)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    {
        let input = VerifyInput {
            proposal: &proposal,
            target_next: Some(&refs),
            logits: None,
            ctx,
        };
        group.bench_function("exact", |b| b.iter(|| black_box(Exact.verify(&input))));
        let mut rho = Rho::new(5.0);
        group.bench_function("rho5", |b| b.iter(|| black_box(rho.verify(&input))));
        // KERV with an 10-action history and a KF fill on every round.
        let mut kerv = Kerv::new(KervConfig {
            threshold: ThresholdPolicy::Constant { r: 1.0 },
            ..KervConfig::paper()
        });
        for i in 0..10 {
            let a: Vec<u32> = (0..7).map(|k| 31_780 + i + k).collect();
            kerv.end_action(&a, &ctx);
        }
        group.bench_function("kerv_kf_fill", |b| {
            b.iter(|| {
                kerv.begin_action(&ctx);
                black_box(kerv.verify(&input))
            })
        });
        let mut kerv_plain = Kerv::new(KervConfig {
            cadence: wasd_verifiers::KfCadence::Never,
            ..KervConfig::paper()
        });
        kerv_plain.begin_action(&ctx);
        group.bench_function("kerv_no_kf", |b| {
            b.iter(|| black_box(kerv_plain.verify(&input)))
        });
    }
    proposal.source = ProposalSource::Retrieval;
    {
        let input = VerifyInput {
            proposal: &proposal,
            target_next: Some(&refs),
            logits: None,
            ctx,
        };
        let mut heisd = HeiSd::default();
        group.bench_function("heisd_sequence", |b| {
            b.iter(|| black_box(heisd.verify(&input)))
        });
        let skip = VerifyInput {
            target_next: None,
            ..input
        };
        let mut heisd_skip = HeiSd::new(HeiSdConfig {
            skip: VerifySkipConfig {
                threshold: 0.0,
                ..VerifySkipConfig::default()
            },
            ..HeiSdConfig::default()
        });
        group.bench_function("heisd_skip", |b| {
            b.iter(|| {
                let w = heisd_skip.wants_target_pass(&proposal, &ctx);
                black_box((w, heisd_skip.verify(&skip)))
            })
        });
    }
    group.finish();
}

/// The retrieval drafter's whole proposal (query + sequence tree) at 10k entries.
fn retrieval_proposal(c: &mut Criterion) {
    let committed = [31_800u32];
    let dim = 1024;
    let store = random_store(10_000, dim, 9);
    let mut drafter = RetrievalDrafter::new(
        store,
        RetrievalConfig {
            key: KeySource::Explicit,
            ..RetrievalConfig::default()
        },
    );
    drafter.set_key(&vec![0.5; dim]);
    let pixels = [0u8; 12];
    let obs = Observation {
        image: ImageView::new(2, 2, 3, &pixels).unwrap(),
        instruction: "pick",
        step: 0,
        proprio: &[],
    };
    let patches = PatchEmbeddings::default();
    let dctx = DraftContext {
        root: 31_800,
        committed: &committed,
        max_depth: 6,
        hidden: None,
        observation: &obs,
        patches: &patches,
        round: 0,
    };
    let mut out = Proposal::new(31_800);
    let mut group = c.benchmark_group("retrieval_propose_1024d");
    group
        .sample_size(20)
        .measurement_time(Duration::from_secs(2));
    group.bench_function("10000_top4_tree", |b| {
        b.iter(|| {
            out.reset(31_800);
            drafter.propose(&dctx, &mut out).unwrap();
            black_box(out.tree.len())
        })
    });
    group.finish();
}

criterion_group!(benches, retrieval, verifiers, retrieval_proposal);
criterion_main!(benches);

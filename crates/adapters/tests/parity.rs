//! Rust + ONNX Runtime against the PyTorch references committed with the tiny fixture
//! (`fixtures/tiny/reference.safetensors`, made by `python -m wasd_train.export_fixtures`).

use std::path::PathBuf;

use wasd_adapters::{codec_from_manifest, OnnxTarget, RuntimeOptions};
use wasd_spec_loop::{
    DraftTree, ImageView, NoDrafter, NoWorldBias, Observation, PatchEmbeddings, Policy,
    TargetModel, WorldBias,
};
use wasd_verifiers::Exact;
use wasd_wab::{OnnxWorldBias, WabForm};

const TOL: f32 = 1e-4;

mod common;
use approx::assert_abs_diff_eq;
use common::Reference;

fn fixture_dir() -> PathBuf {
    common::tiny_dir()
}

fn setup() -> (Reference, OnnxTarget, Vec<u8>) {
    let r = Reference::load(&fixture_dir());
    let t = OnnxTarget::load(&fixture_dir(), &RuntimeOptions::default()).expect("load target");
    let img = r.u8("image");
    (r, t, img)
}

fn obs<'a>(img: &'a [u8], instruction: &'a str) -> Observation<'a> {
    Observation {
        image: ImageView::new(64, 64, 3, img).unwrap(),
        instruction,
        step: 0,
        proprio: &[],
    }
}

/// Prefill exactly as the reference: image features + world bias.
fn prefill(t: &mut OnnxTarget, o: &Observation<'_>) -> (PatchEmbeddings, u32) {
    let mut wab =
        OnnxWorldBias::load(&fixture_dir(), WabForm::Fused, &RuntimeOptions::default()).unwrap();
    let mut p = t.encode_image(o).unwrap();
    let b = wab.bias(o, p.grid, p.width).unwrap().unwrap();
    p.add_bias(&b).unwrap();
    let first = t.prefill(o, &p).unwrap();
    (p, first)
}

#[test]
fn prompt_ids_match_the_python_tokenizer() {
    let (r, t, _) = setup();
    let ids = t.prompter().prompt_ids(&r.meta["instruction"]).unwrap();
    assert_eq!(ids, r.tokens("input_ids"));
}

#[test]
fn vision_and_world_bias_match_pytorch() {
    let (r, mut t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let p = t.encode_image(&o).unwrap();
    assert_abs_diff_eq!(p.data[..], r.f32("image_features")[..], epsilon = TOL);
    for form in [WabForm::Fused, WabForm::Split] {
        let mut wab =
            OnnxWorldBias::load(&fixture_dir(), form, &RuntimeOptions::default()).unwrap();
        let b = wab.bias(&o, p.grid, p.width).unwrap().unwrap();
        assert_abs_diff_eq!(b[..], r.f32("world_bias")[..], epsilon = TOL);
    }
}

#[test]
fn prefill_chain_and_tree_logits_match_pytorch() {
    let (r, mut t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let (_, first) = prefill(&mut t, &o);
    assert_eq!(first as i64, r.i64("prefill.next_token")[0]);
    let v = 512;
    let want = r.f32("prefill.logits");
    let got = t.last_logits().unwrap();
    assert_abs_diff_eq!(got[got.len() - v..], want[want.len() - v..], epsilon = TOL);

    // Chain of 4 new tokens on the prefill cache.
    let chain = r.tokens("chain.input_ids");
    let tree = DraftTree::chain(chain[0], &chain[1..]);
    let mut next = Vec::new();
    t.score(&tree, &mut next).unwrap();
    assert_abs_diff_eq!(
        t.last_logits().unwrap()[..],
        r.f32("chain.logits")[..],
        epsilon = TOL
    );

    // Tree of 6 nodes on a fresh prefill cache.
    let (_, _) = prefill(&mut t, &o);
    let toks = r.tokens("tree.input_ids");
    let parents: Vec<Option<usize>> = r
        .i64("tree.parents")
        .into_iter()
        .map(|p| (p >= 0).then_some(p as usize))
        .collect();
    let tree = DraftTree::from_parents(&toks, &parents).unwrap();
    t.score(&tree, &mut next).unwrap();
    assert_abs_diff_eq!(
        t.last_logits().unwrap()[..],
        r.f32("tree.logits")[..],
        epsilon = TOL
    );
}

#[test]
fn autoregressive_greedy_matches_pytorch_and_decodes_the_action() {
    let (r, t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let codec = codec_from_manifest(t.manifest(), None).unwrap();
    let wab =
        OnnxWorldBias::load(&fixture_dir(), WabForm::Fused, &RuntimeOptions::default()).unwrap();
    let mut policy = Policy::new(t, None::<NoDrafter>, Exact, wab, codec).unwrap();
    let out = policy.act(&o).unwrap();
    assert_eq!(out.tokens, r.tokens("ar.tokens"));
    let want = r.f64("ar.actions");
    for (a, b) in out.action.iter().zip(&want) {
        assert!((a - b).abs() < 1e-9, "{:?} vs {want:?}", out.action);
    }
    assert_eq!(out.stats.target_passes, 7);
}

#[test]
fn plain_target_without_world_bias_matches_its_reference() {
    let (r, t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let codec = codec_from_manifest(t.manifest(), None).unwrap();
    let mut policy = Policy::new(t, None::<NoDrafter>, Exact, NoWorldBias, codec).unwrap();
    assert_eq!(policy.act(&o).unwrap().tokens, r.tokens("ar_no_wab.tokens"));
}

/// After a rejection, the next pass equals a fresh recomputation of the kept prefix.
#[test]
fn kv_rollback_equals_fresh_recomputation() {
    let (r, mut t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let (_, first) = prefill(&mut t, &o);
    // A tree whose node 3 (depth 2 under node 1) is kept; siblings are rejected.
    let tree = DraftTree::from_parents(
        &[first, 420, 423, 325, 320, 330],
        &[None, Some(0), Some(0), Some(1), Some(1), Some(2)],
    )
    .unwrap();
    let mut next = Vec::new();
    t.score(&tree, &mut next).unwrap();
    t.commit(&[0, 1, 3]).unwrap();
    let probe = DraftTree::chain(335, &[469, 352]);
    t.score(&probe, &mut next).unwrap();
    let after_rollback = t.last_logits().unwrap().to_vec();

    // Fresh: prefill, then the kept path as a chain, then the probe.
    let (_, _) = prefill(&mut t, &o);
    t.score(&DraftTree::chain(first, &[420, 325]), &mut next)
        .unwrap();
    t.commit(&[0, 1, 2]).unwrap();
    t.score(&probe, &mut next).unwrap();
    let fresh = t.last_logits().unwrap().to_vec();
    assert_abs_diff_eq!(after_rollback[..], fresh[..], epsilon = 1e-5);
    let (gathers, moves) = t.cache_ops();
    assert!(gathers >= 1 && moves >= 1);
}

/// A fresh target's prefill of `o`, then the drafter's first proposal after it: the drafted
/// tokens (without the root) and the number of prompt rows the target handed the drafter.
fn first_proposal(d: &mut wasd_adapters::OnnxDrafter, o: &Observation<'_>) -> (Vec<u32>, usize) {
    use wasd_spec_loop::Drafter;
    let mut t = OnnxTarget::load(&fixture_dir(), &RuntimeOptions::default()).unwrap();
    let (patches, first) = prefill(&mut t, o);
    let mut prop = wasd_spec_loop::Proposal::new(first);
    let ctx = wasd_spec_loop::DraftContext {
        root: first,
        committed: &[first],
        max_depth: 6,
        hidden: t.hidden_rows(),
        observation: o,
        patches: &patches,
        round: 0,
    };
    d.propose(&ctx, &mut prop).unwrap();
    (
        prop.tree.tokens()[1..].to_vec(),
        t.hidden_rows().unwrap().rows(),
    )
}

fn drafter(mode: wasd_adapters::DraftMode) -> wasd_adapters::OnnxDrafter {
    wasd_adapters::OnnxDrafter::load(
        &fixture_dir().join("drafter"),
        &fixture_dir(),
        mode,
        &RuntimeOptions::default(),
    )
    .expect("load drafter")
}

/// The drafter's first greedy chain equals the PyTorch drafter's, and exact verification with
/// the ONNX drafter (chain and tree) reproduces the target's AR greedy action.
#[test]
fn onnx_drafter_matches_pytorch_and_exact_speculation_is_lossless() {
    use wasd_adapters::DraftMode;
    use wasd_spec_loop::Eagle2Config;
    let (r, t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let ar = r.tokens("ar.tokens");

    // First proposal of a 3-token chain after the prefill.
    let (drafts, _) = first_proposal(&mut drafter(DraftMode::Chain(3)), &o);
    assert_eq!(drafts, r.tokens("drafter.draft_tokens"));

    let codec = || codec_from_manifest(t.manifest(), None).unwrap();
    let wab =
        || OnnxWorldBias::load(&fixture_dir(), WabForm::Fused, &RuntimeOptions::default()).unwrap();

    for mode in [
        DraftMode::Chain(1),
        DraftMode::Chain(4),
        DraftMode::Chain(6),
        DraftMode::Tree(Eagle2Config::default()),
        DraftMode::Tree(Eagle2Config {
            total_tokens: 10,
            depth: 2,
            top_k: 3,
        }),
    ] {
        let target = OnnxTarget::load(&fixture_dir(), &RuntimeOptions::default()).unwrap();
        let mut policy = Policy::new(target, Some(drafter(mode)), Exact, wab(), codec()).unwrap();
        let out = policy.act(&o).unwrap();
        assert_eq!(out.tokens, ar, "{mode:?}");
        assert!(out.stats.target_passes < 7, "{mode:?}: {:?}", out.stats);
        assert_eq!(out.stats.target_passes, 1 + out.stats.rounds);
    }
}

/// The fixture drafter's directory again under a temporary name, its manifest with
/// `prompt_window` set (`None`: the key removed).
fn windowed_drafter_dir(window: Option<i64>) -> PathBuf {
    let src = fixture_dir().join("drafter");
    let dst = std::env::temp_dir().join(format!(
        "wasd-parity-window-{}-{}",
        std::process::id(),
        window.map_or("none".to_string(), |w| w.to_string())
    ));
    std::fs::create_dir_all(&dst).unwrap();
    std::fs::copy(src.join("drafter.onnx"), dst.join("drafter.onnx")).unwrap();
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap()).unwrap();
    match window {
        Some(w) => m["prompt_window"] = w.into(),
        None => {
            m.as_object_mut().unwrap().remove("prompt_window");
        }
    }
    std::fs::write(dst.join("manifest.json"), m.to_string()).unwrap();
    dst
}

/// A drafter with a prompt window prefills only the prompt's last rows: a window as long as the
/// prompt drafts exactly what the unwindowed drafter drafts, a short one drafts from fewer rows
/// and exact verification with it still reproduces the AR action (a window changes proposals,
/// never what is accepted), and a window of 0 is refused at load.
#[test]
fn a_prompt_window_limits_the_drafter_prefill_and_speculation_stays_lossless() {
    use wasd_adapters::{DraftMode, OnnxDrafter};
    use wasd_spec_loop::Eagle2Config;
    let (r, t, img) = setup();
    let o = obs(&img, &r.meta["instruction"]);
    let ar = r.tokens("ar.tokens");
    let load = |w: Option<i64>, mode| {
        OnnxDrafter::load(
            &windowed_drafter_dir(w),
            &fixture_dir(),
            mode,
            &RuntimeOptions::default(),
        )
    };
    let (full, prompt_rows) = first_proposal(&mut load(None, DraftMode::Chain(3)).unwrap(), &o);
    assert_eq!(full, r.tokens("drafter.draft_tokens"));
    let mut long = load(Some(prompt_rows as i64), DraftMode::Chain(3)).unwrap();
    assert_eq!(long.prompt_window(), Some(prompt_rows));
    assert_eq!(
        first_proposal(&mut long, &o).0,
        full,
        "a window covering the whole prompt"
    );
    let mut huge = load(Some(10_000), DraftMode::Chain(3)).unwrap();
    assert_eq!(
        first_proposal(&mut huge, &o).0,
        full,
        "a window longer than the prompt"
    );

    // Fewer rows draft otherwise (on this fixture every short window changes the first chain:
    // were the window ignored, all three would equal `full`).
    for w in [1, 2, 5] {
        let short = first_proposal(&mut load(Some(w), DraftMode::Chain(3)).unwrap(), &o).0;
        assert_ne!(short, full, "window {w}");
    }

    let codec = || codec_from_manifest(t.manifest(), None).unwrap();
    let wab =
        || OnnxWorldBias::load(&fixture_dir(), WabForm::Fused, &RuntimeOptions::default()).unwrap();
    for w in [1, 2, 5] {
        for mode in [
            DraftMode::Chain(1),
            DraftMode::Chain(4),
            DraftMode::Tree(Eagle2Config {
                total_tokens: 10,
                depth: 3,
                top_k: 3,
            }),
        ] {
            let target = OnnxTarget::load(&fixture_dir(), &RuntimeOptions::default()).unwrap();
            let d = load(Some(w), mode).unwrap();
            let mut policy = Policy::new(target, Some(d), Exact, wab(), codec()).unwrap();
            let out = policy.act(&o).unwrap();
            assert_eq!(out.tokens, ar, "window {w}, {mode:?}");
            assert_eq!(out.stats.target_passes, 1 + out.stats.rounds);
        }
    }
    let err = load(Some(0), DraftMode::Chain(3)).unwrap_err().to_string();
    assert!(err.contains("prompt_window"), "{err}");
}

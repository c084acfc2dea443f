//! Cross-frame prefill reuse (`[target.prefill_reuse]`) on real ONNX models: what it reuses,
//! that an unchanged frame decodes what a full prefill decodes, that its memory is episode
//! state (sessions never share it), and that a policy using it never calls itself lossless.

mod common;
use common::{root, test_image};

use wasd_adapters::{DynPolicy, PolicyConfig};
use wasd_spec_loop::{ActionOutput, ImageView, Observation};

/// `configs/<name>` with `overrides` merged over it.
fn config(name: &str, overrides: &str) -> Result<PolicyConfig, String> {
    PolicyConfig::load_with_overrides(&root().join("configs").join(name), overrides)
        .map_err(|e| e.to_string())
}

const REUSE: &str = "[target.prefill_reuse]\nthreshold = 0.999\nmax_age = 4\n";

fn build(name: &str, overrides: &str) -> DynPolicy {
    config(name, overrides).unwrap().build().unwrap()
}

const SIDE: usize = 64;
const KETCHUP: &str = "pick up the ketchup and place it in the basket";
const SOUP: &str = "pick up the alphabet soup and place it in the basket";

fn act(policy: &mut DynPolicy, image: &[u8], instruction: &str) -> ActionOutput {
    let o = Observation {
        image: ImageView::new(SIDE, SIDE, 3, image).unwrap(),
        instruction,
        step: 0,
        proprio: &[],
    };
    policy.act(&o).unwrap()
}

/// Patches of the tiny target's 8 x 8 grid, plus its BOS row.
const REUSABLE_ROWS: u32 = 64 + 1;

#[test]
fn an_unchanged_frame_reuses_every_patch_and_decodes_what_a_full_prefill_decodes() {
    let image = test_image(7, SIDE, SIDE);
    let mut full = build("tiny-ar.toml", "");
    let mut reuse = build("tiny-ar.toml", REUSE);
    let reference = act(&mut full, &image, KETCHUP);
    let first = act(&mut reuse, &image, KETCHUP);
    assert_eq!(first.stats.reused_prefill_rows, 0, "nothing to reuse yet");
    assert_eq!(first.tokens, reference.tokens);
    for _ in 0..3 {
        let again = act(&mut reuse, &image, KETCHUP);
        assert_eq!(again.stats.reused_prefill_rows, REUSABLE_ROWS);
        assert_eq!(again.tokens, reference.tokens);
        for (a, b) in again.action.iter().zip(&reference.action) {
            approx::assert_abs_diff_eq!(a, b, epsilon = 1e-9);
        }
        // The last decode step's logits depend on every prompt row: reused rows at their own
        // positions give the full prefill's values up to summation order.
        let (mine, want) = (last_logits(&reuse), last_logits(&full));
        assert_eq!(mine.len(), want.len());
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
        for (a, b) in mine.iter().zip(&want) {
            approx::assert_abs_diff_eq!(a, b, epsilon = 1e-5 * scale);
        }
    }
}

fn last_logits(policy: &DynPolicy) -> Vec<f32> {
    policy.target().last_logits().expect("logits").to_vec()
}

#[test]
fn rows_are_computed_again_after_max_age_reuses() {
    let image = test_image(7, SIDE, SIDE);
    let mut reuse = build("tiny-ar.toml", REUSE); // max_age = 4
    let reused: Vec<u32> = (0..7)
        .map(|_| act(&mut reuse, &image, KETCHUP).stats.reused_prefill_rows)
        .collect();
    let r = REUSABLE_ROWS;
    assert_eq!(reused, vec![0, r, r, r, r, 0, r]);
}

#[test]
fn another_instruction_or_a_new_episode_reuses_nothing() {
    let image = test_image(7, SIDE, SIDE);
    let mut reuse = build("tiny-ar.toml", REUSE);
    act(&mut reuse, &image, KETCHUP);
    assert_eq!(act(&mut reuse, &image, SOUP).stats.reused_prefill_rows, 0);
    assert_eq!(
        act(&mut reuse, &image, SOUP).stats.reused_prefill_rows,
        REUSABLE_ROWS
    );
    reuse.reset_episode();
    assert_eq!(act(&mut reuse, &image, SOUP).stats.reused_prefill_rows, 0);
}

#[test]
fn a_different_frame_recomputes_the_patches_that_changed() {
    let image = test_image(7, SIDE, SIDE);
    let mut changed = image.clone();
    // Repaint the top-left quarter.
    for y in 0..SIDE / 2 {
        for x in 0..SIDE / 2 {
            for c in 0..3 {
                changed[(y * SIDE + x) * 3 + c] = 255 - changed[(y * SIDE + x) * 3 + c];
            }
        }
    }
    let mut reuse = build("tiny-ar.toml", REUSE);
    act(&mut reuse, &image, KETCHUP);
    let out = act(&mut reuse, &changed, KETCHUP);
    assert!(
        out.stats.reused_prefill_rows < REUSABLE_ROWS,
        "a repainted quarter must change some patches: {}",
        out.stats.reused_prefill_rows
    );
}

/// Two episodes interleaved through one policy, each moving its own state in and out, decode
/// exactly what each decodes alone on a fresh policy: the prefill memory never crosses over.
#[test]
fn interleaved_episodes_keep_their_own_prefill_memory() {
    let frames_a: Vec<Vec<u8>> = [1, 1, 2, 2, 1].map(|s| test_image(s, SIDE, SIDE)).into();
    let frames_b: Vec<Vec<u8>> = [5, 5, 5, 6, 6].map(|s| test_image(s, SIDE, SIDE)).into();
    let alone = |frames: &[Vec<u8>], instruction: &str| -> Vec<(Vec<u32>, u32)> {
        let mut p = build("tiny-ar.toml", REUSE);
        let mut ep = p.begin_episode();
        frames
            .iter()
            .map(|f| {
                let o = Observation {
                    image: ImageView::new(SIDE, SIDE, 3, f).unwrap(),
                    instruction,
                    step: 0,
                    proprio: &[],
                };
                let out = p.act_in_episode(&mut ep, &o).unwrap();
                (out.tokens, out.stats.reused_prefill_rows)
            })
            .collect()
    };
    let want_a = alone(&frames_a, KETCHUP);
    let want_b = alone(&frames_b, KETCHUP);
    assert!(want_a.iter().any(|(_, r)| *r > 0) && want_b.iter().any(|(_, r)| *r > 0));

    let mut p = build("tiny-ar.toml", REUSE);
    let (mut ea, mut eb) = (p.begin_episode(), p.begin_episode());
    let (mut got_a, mut got_b) = (vec![], vec![]);
    for (fa, fb) in frames_a.iter().zip(&frames_b) {
        for (ep, f, got) in [(&mut ea, fa, &mut got_a), (&mut eb, fb, &mut got_b)] {
            let o = Observation {
                image: ImageView::new(SIDE, SIDE, 3, f).unwrap(),
                instruction: KETCHUP,
                step: 0,
                proprio: &[],
            };
            let out = p.act_in_episode(ep, &o).unwrap();
            got.push((out.tokens, out.stats.reused_prefill_rows));
        }
    }
    assert_eq!(got_a, want_a);
    assert_eq!(got_b, want_b);
}

#[test]
fn a_policy_with_prefill_reuse_is_never_lossless_and_keeps_episode_state() {
    let ar = build("tiny-ar.toml", "");
    assert!(ar.is_lossless() && !ar.has_episode_state());
    let reuse = build("tiny-ar.toml", REUSE);
    assert!(!reuse.is_lossless());
    assert!(reuse.has_episode_state());
    let exact = build("tiny-exact-chain.toml", REUSE);
    assert!(!exact.is_lossless());
}

#[test]
fn out_of_range_knobs_are_config_errors() {
    for bad in [
        "threshold = 1.5",
        "threshold = 0.0",
        "threshold = 0.9\nmax_age = 0",
    ] {
        let err = config("tiny-ar.toml", &format!("[target.prefill_reuse]\n{bad}\n"))
            .unwrap()
            .build()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("target.prefill_reuse"), "{bad}: {err}");
    }
}

/// When only the last patches change, every reused row's keys and values depend on rows that
/// did not change (the attention is causal), so the reuse pass must give the full prefill's
/// first-token logits: a check of the positions, the bias and the loaded rows that does not rest
/// on identical frames.
#[test]
fn reusing_the_unchanged_leading_patches_is_exact_up_to_summation_order() {
    use wasd_adapters::{OnnxTarget, PrefillReuseConfig, RuntimeOptions};
    use wasd_spec_loop::TargetModel;
    let dir = root().join("fixtures/tiny");
    let image = test_image(7, SIDE, SIDE);
    let o = Observation {
        image: ImageView::new(SIDE, SIDE, 3, &image).unwrap(),
        instruction: KETCHUP,
        step: 0,
        proprio: &[],
    };
    let mut full = OnnxTarget::load(&dir, &RuntimeOptions::default()).unwrap();
    let mut reuse = OnnxTarget::load(&dir, &RuntimeOptions::default()).unwrap();
    reuse
        .set_prefill_reuse(Some(PrefillReuseConfig {
            threshold: 0.999,
            max_age: 4,
        }))
        .unwrap();
    let before = full.encode_image(&o).unwrap();
    let mut after = before.clone();
    let w = after.width;
    let n = after.grid.0 * after.grid.1;
    for (i, x) in after.data[(n - 5) * w..].iter_mut().enumerate() {
        *x = -*x + (i % 7) as f32 * 0.1; // the last 5 patches: nothing like before
    }
    reuse.prefill(&o, &before).unwrap();
    let first = reuse.prefill(&o, &after).unwrap();
    assert_eq!(reuse.reused_prefill_rows(), 1 + n - 5);
    assert_eq!(first, full.prefill(&o, &after).unwrap());
    let (mine, want) = (reuse.last_logits().unwrap(), full.last_logits().unwrap());
    let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
    for (a, b) in mine.iter().zip(want) {
        approx::assert_abs_diff_eq!(a, b, epsilon = 1e-5 * scale);
    }
    // And the decode steps after it see the same cache.
    let tree = wasd_spec_loop::DraftTree::new(first);
    let (mut t_reuse, mut t_full) = (Vec::new(), Vec::new());
    reuse.score(&tree, &mut t_reuse).unwrap();
    full.score(&tree, &mut t_full).unwrap();
    assert_eq!(t_reuse, t_full);
}

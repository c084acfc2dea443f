//! The query schedule on real ONNX models: the adaptive draft shape (`shape = "auto"`) and the
//! concurrent world bias must not change what a lossless policy decodes.

mod common;
use common::{root, test_image};

use std::path::Path;

use wasd_adapters::PolicyConfig;
use wasd_spec_loop::{ImageView, Observation, RoundMode};

/// `configs/<name>` with `overrides` merged over it.
fn config(name: &str, overrides: &str) -> PolicyConfig {
    PolicyConfig::load_with_overrides(&root().join("configs").join(name), overrides)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

const INSTRUCTIONS: [&str; 2] = [
    "pick up the ketchup and place it in the basket",
    "pick up the alphabet soup and place it in the basket",
];

/// Every image's tokens, `passes` times over 6 images.
fn decode(cfg: &PolicyConfig, passes: usize) -> (Vec<Vec<u32>>, Vec<Vec<RoundMode>>) {
    let mut policy = cfg.build().unwrap();
    let images: Vec<Vec<u8>> = (0..6).map(|s| test_image(100 + s, 64, 64)).collect();
    let mut tokens = vec![];
    let mut modes = vec![];
    for _ in 0..passes {
        for (i, img) in images.iter().enumerate() {
            let o = Observation {
                image: ImageView::new(64, 64, 3, img).unwrap(),
                instruction: INSTRUCTIONS[i % 2],
                step: i,
                proprio: &[],
            };
            let out = policy.act(&o).unwrap();
            tokens.push(out.tokens);
            modes.push(out.stats.modes);
        }
    }
    (tokens, modes)
}

/// Exact verification with an adaptive chain reproduces AR token for token, through the
/// calibration schedule (chain lengths 0..=gamma, AR actions included) and after it, whatever
/// the plan is. The calibration actions must really mix AR and drafted rounds.
#[test]
fn auto_shape_under_exact_verification_reproduces_ar() {
    let (ar, _) = decode(&config("tiny-ar.toml", ""), 3);
    let auto = config(
        "tiny-exact-chain.toml",
        "[drafter]\nshape = \"auto\"\ngamma = 3\ncalibration = 8\n",
    );
    assert!(auto.auto_shape().is_some());
    let (tokens, modes) = decode(&auto, 3);
    assert_eq!(tokens, ar);
    let all: Vec<RoundMode> = modes.concat();
    assert!(all.contains(&RoundMode::Autoregressive), "{all:?}");
    assert!(all.contains(&RoundMode::Drafter), "{all:?}");
}

/// A relaxed verifier's adaptive shape freezes its plan after calibration: later passes over
/// the same observations decode the same tokens.
#[test]
fn auto_shape_under_a_relaxed_verifier_freezes_after_calibration() {
    let cfg = config(
        "tiny-exact-chain.toml",
        "[drafter]\nshape = \"auto\"\ngamma = 2\ncalibration = 6\n[verifier]\nkind = \"rho\"\nrho = 10\n",
    );
    let (tokens, _) = decode(&cfg, 3);
    // 6 images per pass, calibration = the first pass: passes 2 and 3 use the frozen plan.
    assert_eq!(tokens[6..12], tokens[12..18]);
}

/// The concurrent world bias decodes the same tokens as the sequential one.
#[test]
fn concurrent_world_bias_changes_nothing() {
    let seq = config(
        "tiny-exact-chain.toml",
        "[runtime]\nconcurrent_world_bias = false\n",
    );
    let conc = config(
        "tiny-exact-chain.toml",
        "[runtime]\nconcurrent_world_bias = true\n",
    );
    assert!(conc.runtime.concurrent_world_bias());
    assert_eq!(decode(&seq, 2).0, decode(&conc, 2).0);
}

/// `auto` needs an eagle chain drafter; runtime options are checked.
#[test]
fn bad_schedule_settings_are_errors() {
    let tree = config("tiny-exact-tree.toml", "[drafter]\nshape = \"auto\"\n");
    // a tree-shaped drafter directory is fine: `auto` drafts chains from it
    assert!(tree.build().is_ok());
    let err = config("tiny-ar.toml", "[runtime]\noptimization = \"max\"\n")
        .build()
        .err()
        .expect("an unknown optimization level is an error")
        .to_string();
    assert!(err.contains("runtime.optimization"), "{err}");
    let p: &Path = &root().join("configs/tiny-ar.toml");
    let err = PolicyConfig::load_with_overrides(p, "[runtime]\nthreads = 2\n")
        .expect_err("unknown keys are errors")
        .to_string();
    assert!(err.contains("threads"), "{err}");
}

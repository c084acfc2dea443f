//! Prefill drafting (`[drafter] prefill_draft = "previous-action"`) on real ONNX models: the
//! previous action scored in the prefill pass. Under exact verification it must reproduce AR
//! token for token, with or without a drafter for the rest of the action; its episode state
//! must move with the episode; configs it cannot serve are refused at load.

mod common;
use common::{root, test_image};

use wasd_adapters::PolicyConfig;
use wasd_spec_loop::{ActionOutput, ImageView, Observation, RoundMode};

fn config(name: &str, overrides: &str) -> PolicyConfig {
    PolicyConfig::load_with_overrides(&root().join("configs").join(name), overrides)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
}

const PREFILL_DRAFT: &str = "[drafter]\nprefill_draft = \"previous-action\"\n";

/// One episode of 12 frames from 4 images: repeats (the draft should be accepted whole) and
/// changes (it should be cut short).
fn episode_images() -> Vec<Vec<u8>> {
    let images: Vec<Vec<u8>> = (0..4).map(|s| test_image(300 + s, 64, 64)).collect();
    [0, 0, 1, 1, 1, 2, 0, 0, 3, 3, 2, 2]
        .iter()
        .map(|&i| images[i].clone())
        .collect()
}

/// Every action of one episode (no reset between frames).
fn run_episode(cfg: &PolicyConfig) -> Vec<ActionOutput> {
    let mut policy = cfg.build().unwrap();
    policy.reset_episode();
    episode_images()
        .iter()
        .enumerate()
        .map(|(step, img)| {
            let o = Observation {
                image: ImageView::new(64, 64, 3, img).unwrap(),
                instruction: "pick up the ketchup and place it in the basket",
                step,
                proprio: &[],
            };
            policy.act(&o).unwrap()
        })
        .collect()
}

fn tokens(outs: &[ActionOutput]) -> Vec<Vec<u32>> {
    outs.iter().map(|o| o.tokens.clone()).collect()
}

/// Exact verification of the previous action in the prefill pass repeats AR's tokens, and the
/// draft really is used: every action after the first is a prefill-draft round, repeated
/// frames are decided in that one pass, and changed frames fall back to decoding.
#[test]
fn exact_prefill_drafts_reproduce_ar() {
    let ar = run_episode(&config("tiny-ar.toml", ""));
    let drafted = run_episode(&config("tiny-ar.toml", PREFILL_DRAFT));
    assert_eq!(tokens(&drafted), tokens(&ar));
    assert_ne!(
        drafted[0].stats.modes.first(),
        Some(&RoundMode::PrefillDraft)
    );
    for o in &drafted[1..] {
        assert_eq!(o.stats.modes.first(), Some(&RoundMode::PrefillDraft));
    }
    let one_pass = drafted
        .iter()
        .filter(|o| o.stats.target_passes == 1)
        .count();
    assert!(
        one_pass >= 5,
        "{one_pass} actions decided in the prefill pass"
    );
    let ar_passes: u32 = ar.iter().map(|o| o.stats.target_passes).sum();
    let passes: u32 = drafted.iter().map(|o| o.stats.target_passes).sum();
    assert!(passes < ar_passes, "{passes} passes vs AR {ar_passes}");
}

/// With a drafter for the rest of the action (chain and tree), exact prefill drafting still
/// repeats AR token for token: the drafter picks up after the prefill's accepted rows.
#[test]
fn exact_prefill_drafts_with_a_drafter_reproduce_ar() {
    let ar = tokens(&run_episode(&config("tiny-ar.toml", "")));
    for name in ["tiny-exact-chain.toml", "tiny-exact-tree.toml"] {
        let outs = run_episode(&config(name, PREFILL_DRAFT));
        assert_eq!(tokens(&outs), ar, "{name}");
        let modes: Vec<RoundMode> = outs.iter().flat_map(|o| o.stats.modes.clone()).collect();
        assert!(
            modes.contains(&RoundMode::PrefillDraft),
            "{name}: {modes:?}"
        );
        assert!(modes.contains(&RoundMode::Drafter), "{name}: {modes:?}");
    }
}

/// A relaxed verifier over prefill drafts is lossy but deterministic: the same episode twice
/// gives the same actions; its first action (no draft yet) is AR's.
#[test]
fn relaxed_prefill_drafts_are_deterministic() {
    let cfg = config(
        "tiny-ar.toml",
        "[drafter]\nprefill_draft = \"previous-action\"\nprefill_draft_rho = 10\n",
    );
    let policy = cfg.build().unwrap();
    assert!(!policy.is_lossless());
    assert!(!policy.is_autoregressive());
    let a = run_episode(&cfg);
    let b = run_episode(&cfg);
    assert_eq!(tokens(&a), tokens(&b));
    let ar = run_episode(&config("tiny-ar.toml", ""));
    assert_eq!(a[0].tokens, ar[0].tokens);
}

/// The previous action is episode state: two episodes interleaved through one policy with
/// `act_in_episode` decode what each decodes alone, and a fresh episode has no draft.
#[test]
fn prefill_draft_state_moves_with_the_episode() {
    let cfg = config(
        "tiny-ar.toml",
        "[drafter]\nprefill_draft = \"previous-action\"\nprefill_draft_rho = 10\n",
    );
    let alone = tokens(&run_episode(&cfg));
    let mut policy = cfg.build().unwrap();
    assert!(policy.has_episode_state());
    let (mut e1, mut e2) = (policy.begin_episode(), policy.begin_episode());
    let other = test_image(999, 64, 64);
    let mut got = vec![];
    let instruction = "pick up the ketchup and place it in the basket";
    for img in episode_images() {
        let o = Observation {
            image: ImageView::new(64, 64, 3, &img).unwrap(),
            instruction,
            step: 0,
            proprio: &[],
        };
        got.push(policy.act_in_episode(&mut e1, &o).unwrap().tokens);
        let o = Observation {
            image: ImageView::new(64, 64, 3, &other).unwrap(),
            ..o
        };
        let out = policy.act_in_episode(&mut e2, &o).unwrap();
        if e2.step() > 1 {
            assert_eq!(out.stats.modes.first(), Some(&RoundMode::PrefillDraft));
        }
    }
    assert_eq!(got, alone);
}

/// Configs prefill drafting cannot serve are load errors that say why.
#[test]
fn unsupported_prefill_draft_configs_are_refused() {
    let cases = [
        ("[drafter]\nprefill_draft = \"yesterday\"\n", "prefill_draft `yesterday`"),
        (
            "[drafter]\nprefill_draft = \"previous-action\"\n[verifier]\nkind = \"kerv\"\n",
            "exact, rho",
        ),
        (
            "[drafter]\nprefill_draft = \"previous-action\"\n[target.prefill_reuse]\nthreshold = 0.01\n",
            "prefill reuse",
        ),
    ];
    for (over, want) in cases {
        let err = match config("tiny-ar.toml", over).build() {
            Ok(_) => panic!("{over} was accepted"),
            Err(e) => e.to_string(),
        };
        assert!(err.contains(want), "{over}: {err}");
    }
}

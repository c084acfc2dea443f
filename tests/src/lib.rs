//! Cross-crate conformance suite for wasd (see `tests/`). The library part holds shared
//! helpers: the drafter × verifier matrix the suite runs.

use wasd_spec_loop::test_support::{DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget};
use wasd_spec_loop::{
    ActionOutput, Eagle2Config, ImageView, NoWorldBias, Observation, Policy, SpecError, Verifier,
};

/// Vocabulary base of the synthetic models (action tokens 256..512).
pub const VOCAB_BASE: u32 = 512;

/// Every drafter behaviour the suite exercises.
pub fn behaviors(seed: u64) -> Vec<DraftBehavior> {
    vec![
        DraftBehavior::Perfect,
        DraftBehavior::OffBy(1),
        DraftBehavior::OffBy(-3),
        DraftBehavior::OffBy(12),
        DraftBehavior::Random(seed),
        DraftBehavior::Adversarial(0),
        DraftBehavior::Adversarial(5),
    ]
}

/// Every draft shape the suite exercises.
pub fn shapes() -> Vec<DraftShape> {
    vec![
        DraftShape::Chain(1),
        DraftShape::Chain(3),
        DraftShape::Chain(6),
        DraftShape::Chain(9),
        DraftShape::Tree(Eagle2Config::default()),
        DraftShape::Tree(Eagle2Config {
            total_tokens: 12,
            depth: 2,
            top_k: 3,
        }),
    ]
}

/// Decodes one action with a synthetic target, a synthetic drafter (or none) and `verifier`.
pub fn run_one(
    target: &SyntheticTarget,
    drafter: Option<(DraftBehavior, DraftShape)>,
    verifier: impl Verifier,
    obs: &Observation<'_>,
) -> Result<ActionOutput, SpecError> {
    let codec = Box::new(target.codec());
    let drafter = drafter.map(|(b, s)| SyntheticDrafter::new(target, b, s));
    let mut policy = Policy::new(target.clone(), drafter, verifier, NoWorldBias, codec)?;
    policy.act(obs)
}

/// An observation over borrowed pixels.
pub fn observation<'a>(pixels: &'a [u8], instruction: &'a str, step: usize) -> Observation<'a> {
    Observation {
        image: ImageView::new(4, 4, 3, pixels).expect("4x4 RGB"),
        instruction,
        step,
        proprio: &[],
    }
}

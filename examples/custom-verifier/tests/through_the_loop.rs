//! The custom verifier runs through the generic loop with any drafter, chain or tree.

use custom_verifier::GripperStrict;
use wasd_spec_loop::test_support::{
    check_action_against, context_seed, test_image, DraftBehavior, DraftShape, SyntheticDrafter,
    SyntheticTarget,
};
use wasd_spec_loop::{Eagle2Config, ImageView, NoWorldBias, Observation, Policy, TokenSource};

#[test]
fn gripper_strict_keeps_the_gripper_exact_and_the_arm_within_tolerance() {
    for seed in 0..40u64 {
        let mut target = SyntheticTarget::new(seed, 512);
        target.f.max_step = 4;
        let pixels = test_image(seed, 4, 4);
        let obs = Observation {
            image: ImageView::new(4, 4, 3, &pixels).unwrap(),
            instruction: "pick up the black bowl",
            step: 0,
            proprio: &[],
        };
        for shape in [
            DraftShape::Chain(6),
            DraftShape::Tree(Eagle2Config::default()),
        ] {
            let drafter = SyntheticDrafter::new(&target, DraftBehavior::OffBy(2), shape);
            let codec = target.codec();
            let mut policy = Policy::new(
                target.clone(),
                Some(drafter),
                GripperStrict { tolerance: 3.0 },
                NoWorldBias,
                Box::new(codec.clone()),
            )
            .unwrap();
            let out = policy.act(&obs).unwrap();
            assert_eq!(out.tokens.len(), 7);
            check_action_against(&target.f, &codec, &obs, &out.tokens, &out.sources, 3.0).unwrap();
            // The gripper token, if drafted, equals the reference exactly.
            if out.sources[6] == TokenSource::Draft {
                let r = target.f.reference(context_seed(&obs), &out.tokens[..6]);
                assert_eq!(out.tokens[6], r);
            }
            // Off-by-2 drafts are within tolerance on arm DoFs, so something was accepted.
            assert!(out.stats.accepted_tokens() > 0);
        }
    }
}

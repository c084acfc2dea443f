//! Episode state as a value (issue 46): KERV's episode moved out of a policy and back with
//! `Policy::act_in_episode` gives, for two interleaved episodes, exactly the actions of each
//! episode decoded alone; interleaving them in one policy without moving the state does not;
//! a state cannot be restored into a part that did not make it.

use wasd_spec_loop::test_support::{
    test_image, DraftBehavior, DraftShape, SyntheticDrafter, SyntheticTarget,
};
use wasd_spec_loop::{Episode, ImageView, NoWorldBias, Observation, Policy, SpecError, Verifier};
use wasd_verifiers::{Kerv, KervConfig, Rho};

const STEPS: usize = 16;

fn target() -> SyntheticTarget {
    let mut t = SyntheticTarget::new(7, 512);
    t.f.eos_one_in = 0;
    t.f.max_step = 6;
    t
}

fn policy<V: Verifier>(
    t: &SyntheticTarget,
    v: V,
) -> Policy<SyntheticTarget, SyntheticDrafter, V, NoWorldBias> {
    let d = SyntheticDrafter::new(t, DraftBehavior::OffBy(9), DraftShape::Chain(6));
    Policy::new(t.clone(), Some(d), v, NoWorldBias, Box::new(t.codec())).unwrap()
}

fn pixels(episode: u64, step: usize) -> Vec<u8> {
    test_image(episode * 1000 + step as u64 / 2, 4, 4)
}

fn obs<'a>(px: &'a [u8], step: usize) -> Observation<'a> {
    Observation {
        image: ImageView::new(4, 4, 3, px).unwrap(),
        instruction: "put the bowl on the plate",
        step,
        proprio: &[],
    }
}

fn alone(t: &SyntheticTarget, episode: u64) -> Vec<Vec<u32>> {
    let mut p = policy(t, Kerv::new(KervConfig::paper()));
    p.reset_episode();
    (0..STEPS)
        .map(|s| p.act(&obs(&pixels(episode, s), s)).unwrap().tokens)
        .collect()
}

#[test]
fn interleaved_episodes_give_the_actions_decoded_alone() {
    let t = target();
    let (ref_a, ref_b) = (alone(&t, 1), alone(&t, 2));
    let mut p = policy(&t, Kerv::new(KervConfig::paper()));
    assert!(p.has_episode_state());
    let (mut ea, mut eb): (Episode, Episode) = (p.begin_episode(), p.begin_episode());
    let (mut got_a, mut got_b) = (Vec::new(), Vec::new());
    for s in 0..STEPS {
        // obs.step is ignored: the episode's own step is used and advanced.
        got_a.push(
            p.act_in_episode(&mut ea, &obs(&pixels(1, s), 999))
                .unwrap()
                .tokens,
        );
        got_b.push(
            p.act_in_episode(&mut eb, &obs(&pixels(2, s), 999))
                .unwrap()
                .tokens,
        );
    }
    assert_eq!((ea.step(), eb.step()), (STEPS, STEPS));
    assert_eq!(got_a, ref_a);
    assert_eq!(got_b, ref_b);

    // The same interleaving without moving the state mixes the episodes.
    p.reset_episode();
    let (mut mix_a, mut mix_b) = (Vec::new(), Vec::new());
    for s in 0..STEPS {
        mix_a.push(p.act(&obs(&pixels(1, s), s)).unwrap().tokens);
        mix_b.push(p.act(&obs(&pixels(2, s), s)).unwrap().tokens);
    }
    assert!(
        mix_a != ref_a || mix_b != ref_b,
        "mixing changed nothing: this test could not tell"
    );
}

#[test]
fn an_episode_moves_between_policies_built_alike() {
    let t = target();
    let ref_a = alone(&t, 1);
    let (mut p1, mut p2) = (
        policy(&t, Kerv::new(KervConfig::paper())),
        policy(&t, Kerv::new(KervConfig::paper())),
    );
    let mut ep = p1.begin_episode();
    let got: Vec<Vec<u32>> = (0..STEPS)
        .map(|s| {
            let p = if s % 3 == 0 { &mut p1 } else { &mut p2 };
            p.act_in_episode(&mut ep, &obs(&pixels(1, s), 0))
                .unwrap()
                .tokens
        })
        .collect();
    assert_eq!(got, ref_a);
}

#[test]
fn a_foreign_state_is_refused() {
    let t = target();
    let mut kerv = policy(&t, Kerv::new(KervConfig::paper()));
    let mut rho = policy(&t, Rho::new(5.0));
    assert!(!rho.has_episode_state());
    let mut ep = kerv.begin_episode();
    kerv.act_in_episode(&mut ep, &obs(&pixels(1, 0), 0))
        .unwrap();
    let e = rho.restore_episode(ep).unwrap_err();
    assert!(matches!(e, SpecError::Incompatible(_)), "{e}");
    // A stateless policy takes and restores empty episodes.
    let empty = rho.take_episode();
    rho.restore_episode(empty).unwrap();
}

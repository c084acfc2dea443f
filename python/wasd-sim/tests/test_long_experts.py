"""LIBERO-10 experts (``wasd_sim.long_experts``): two steps in one episode, real simulator."""
import pytest

from wasd_sim import env as E
from wasd_sim import experts as X
from wasd_sim import long_experts as L


@pytest.mark.parametrize("task, noisy, settles", [
    (0, (3, 3), True),  # two cans into the basket, one either side of its centre; the milk falls first
    (4, (2, 2), False),  # two mugs, pinched by their wall, onto two plates; nothing moves at the start
])
def test_two_step_task_succeeds_with_both_steps_done(task, noisy, settles):
    """``expert_for`` gives the task a ``SequenceExpert``; it waits while something in the scene
    still moves, runs both pick-and-place steps one after the other and succeeds from init state 0
    and, with xyz noise, from another."""
    from wasd_sim.expert_episodes import run_episode

    env = E.make_env("libero_10", task, resolution=128)
    try:
        assert isinstance(X.expert_for("libero_10", env.task.name), L.SequenceExpert)
        r = run_episode(env, 0, geometry=False)
        episode, seed = noisy
        noisy_run = run_episode(env, episode, noise=0.2, seed=seed, geometry=False)
    finally:
        env.close()
    assert r["success"], r
    steps = {name.split(".")[0] for name in r["phases"] if "." in name}
    assert steps == {"0", "1"} and (r["phases"][0] == "settle") == settles, r["phases"]
    assert noisy_run["success"], noisy_run


def test_basket_steps_lower_into_the_basket_on_either_side():
    """No simulator: a basket step's plan lowers the object below the rim, at its own side."""
    first, second = L.STEPS[next(t for t in L.STEPS if "tomato_sauce" in t)]
    a = first.expert("libero_10", "t").plan
    b = second.expert("libero_10", "t").plan
    assert a.place_drop == b.place_drop == L.INTO_BASKET < 0
    assert a.place_offset == (0.0, -L.BASKET_SPREAD) and b.place_offset == (0.0, L.BASKET_SPREAD)
    assert a.grasp_offsets == (0.0,)  # a can: centre grasp only
    mug = L.STEPS[next(t for t in L.STEPS if "yellow_and_white_mug_on_the_right" in t)][0]
    assert mug.expert("libero_10", "t").plan.place_drop > 0  # a plate: from above, as elsewhere


def test_tasks_without_an_expert_and_options_it_does_not_model_are_refused():
    with pytest.raises(NotImplementedError, match="no scripted expert yet"):
        X.expert_for("libero_10", "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy")
    name = next(iter(L.STEPS))
    with pytest.raises(ValueError, match="only independent xyz noise"):
        X.expert_for("libero_10", name, rot_noise=0.1)
    with pytest.raises(ValueError, match="libero_10"):
        L.SequenceExpert("libero_object", name)

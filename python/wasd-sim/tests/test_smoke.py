"""Smoke tests (CPU, < 3 min): env conventions, near-contact geometry, expert, HDF5 collection."""
import math

import numpy as np
import pytest

from wasd_sim import env as E
from wasd_sim import experts as X
from wasd_sim import geometry as G

SUITE, TASK = "libero_spatial", 0  # bowl between plate and ramekin -> plate (short expert episode)


@pytest.fixture(scope="module")
def env():
    e = E.make_env(SUITE, TASK, resolution=256)
    yield e
    e.close()


def test_conventions(env):
    assert env.max_steps == 220
    assert E.MAX_STEPS["libero_object"] == 280
    assert env.n_init_states == 50
    assert env.instruction.startswith("pick up the black bowl")


def test_image_shape_and_rotation(env):
    obs = env.reset_to_init_state(0)
    raw = obs["agentview_image"]
    img = env.image(obs)
    assert raw.shape == (256, 256, 3) and raw.dtype == np.uint8
    assert img.shape == (256, 256, 3)
    assert np.array_equal(img, raw[::-1, ::-1])
    assert img.std() > 5  # not a blank frame
    assert E.resize_image(img, 128).shape == (128, 128, 3)
    # only the policy's camera is rendered
    assert not any(k.startswith("robot0_eye_in_hand") for k in obs)


def test_episode_start_does_not_depend_on_the_episode_before():
    """LIBERO-Spatial task 4 (the cabinet scene): reusing one LIBERO env, the cabinet and stove of
    init state 46 stood up to 1.2 cm elsewhere after init state 45 had been reset in the same env
    than in a fresh env (fixture placements are in the model, not in the init state; reseeding
    before the reset did not pin them), and the episodes diverged from there. With the default
    ``fresh_env_per_episode`` the second reset rebuilds the env and both starts are identical."""
    def start(env, ep):
        env.reset_to_init_state(ep)
        return env.sim.model._model.body_pos.copy(), env.sim.get_state().flatten()

    a = E.make_env(SUITE, 4, resolution=64)
    b = E.make_env(SUITE, 4, resolution=64)
    try:
        start(a, 45)
        pos_a, state_a = start(a, 46)
        pos_b, state_b = start(b, 46)
        builds = (a.builds, b.builds)
    finally:
        a.close()
        b.close()
    assert np.array_equal(pos_a, pos_b), np.abs(pos_a - pos_b).max()
    assert np.array_equal(state_a, state_b)
    assert builds == (2, 1)  # the second episode of `a` got a new env


def test_expert_geometry_short_episode(env):
    env.reset_to_init_state(0)
    ex = X.WaypointExpert(SUITE, env.task.name)
    ex.reset(env)
    tr = G.GeometryTracker()
    tr.reset(env)
    d0 = tr.geom.measure(env)
    assert d0["finger_object"] > 0.02, d0  # far from the object at reset
    obs = env.last_obs
    axis0 = G.approach_axis(obs["robot0_eef_quat"])
    fo, tilt = [], []
    for _ in range(60):
        obs, r, done, info = env.step(ex.act(env, obs))
        fo.append(tr.step(env)["finger_object"])
        tilt.append(float(G.tilt_deg(axis0, obs["robot0_eef_quat"])))
        if done:
            break
    fo = np.array(fo)
    assert np.all(np.isfinite(fo))
    # the expert holds the gripper's approach axis (its LIBERO-Spatial demos: p90 <= 8.7 degrees per task)
    assert 0.0 <= max(tilt) < 10.0, max(tilt)
    assert all(math.isfinite(v) for v in tr.episode_min().values())
    # approaching: the distance decreases during the first phases ...
    assert fo[10] < fo[0] and fo[20] < fo[10]
    # ... and the grasp is a contact (<= ~0)
    assert fo.min() <= 1e-3, fo.min()


def test_approach_axis_and_tilt():
    """The approach axis is the rotation's z axis (robosuite quaternions are x, y, z, w); a turn
    about it is no tilt, a turn about a horizontal axis tilts it by the turn's angle."""
    ident = [0.0, 0.0, 0.0, 1.0]
    assert np.allclose(G.approach_axis(ident), [0, 0, 1])
    h = np.sqrt(0.5)
    assert np.allclose(G.approach_axis([h, 0, 0, h]), [0, -1, 0])  # 90 degrees about x: z -> -y
    top_down = [1.0, 0.0, 0.0, 0.0]  # 180 degrees about x: pointing down, as LIBERO's gripper starts
    down = G.approach_axis(top_down)
    assert np.allclose(down, [0, 0, -1])
    s, c = np.sin(np.radians(35) / 2), np.cos(np.radians(35) / 2)

    qmul = G._qmul  # x, y, z, w
    yawed = qmul(top_down, [0, 0, s, c])   # 35 degrees about the gripper's own z axis
    tilted = qmul(top_down, [s, 0, 0, c])  # 35 degrees about its x axis
    assert abs(float(G.tilt_deg(down, yawed))) < 1e-6
    assert abs(float(G.tilt_deg(down, tilted)) - 35.0) < 1e-6
    assert np.allclose(G.tilt_deg(down, np.array([top_down, tilted])), [0.0, 35.0])  # batched
    # untilt_rotvec: the shortest turn back onto a target axis, perpendicular to both (no yaw)
    r = G.untilt_rotvec(G.DOWN, tilted)
    assert abs(np.degrees(np.linalg.norm(r)) - 35.0) < 1e-6 and abs(r @ G.approach_axis(tilted)) < 1e-9
    k, ang = r / np.linalg.norm(r), np.linalg.norm(r)
    z = G.approach_axis(tilted)  # Rodrigues: rotating z by r lands on DOWN
    turned = z * np.cos(ang) + np.cross(k, z) * np.sin(ang) + k * (k @ z) * (1 - np.cos(ang))
    assert np.allclose(turned, G.DOWN)
    assert np.allclose(G.untilt_rotvec(G.DOWN, yawed), 0.0)
    # yaw_carried_axis: a world-frame yaw carries the start axis along, a tilt does not move it
    start = qmul([s, 0, 0, c], top_down)  # a start pose 35 degrees off vertical
    sy, cy = np.sin(np.radians(60) / 2), np.cos(np.radians(60) / 2)
    turned_q = qmul([0, 0, sy, cy], start)  # 60 degrees about the world vertical
    assert np.allclose(G.yaw_carried_axis(start, turned_q), G.approach_axis(turned_q))
    assert np.allclose(G.untilt_rotvec(G.yaw_carried_axis(start, turned_q), turned_q), 0.0)
    assert np.allclose(G.yaw_carried_axis(start, qmul([s, 0, 0, c], start)), G.approach_axis(start))


def test_settle_variant_ends_the_close_hold_when_the_fingers_stop(env):
    """``variant="settle"``: the close phase ends once the finger aperture stops changing (before
    the default variant's fixed 15-step hold), the descent is capped at DESCEND_SPEED, and an
    unknown variant is refused."""
    with pytest.raises(ValueError, match="unknown expert variant"):
        X.WaypointExpert(SUITE, env.task.name, variant="fast")
    obs = env.reset_to_init_state(0)
    ex = X.WaypointExpert(SUITE, env.task.name, variant="settle")
    ex.reset(env)
    phases, descend = [], []
    for _ in range(80):
        a = ex.act(env, obs)
        phases.append(ex.phase.name)
        if ex.phase.name == "descend":
            descend.append(np.abs(a[:3]).max())
        obs, r, done, info = env.step(a)
        if ex.phase.name == "lift" or done:
            break
    assert "close" in phases and phases[-1] == "lift", phases
    n_close = phases.count("close")
    assert X.WaypointExpert.SETTLE_MIN <= n_close < 15, n_close
    assert descend and max(descend) <= X.WaypointExpert.DESCEND_SPEED + 1e-9


def test_press_variant_closes_above_the_grasp_point_and_keeps_descending(env):
    """``variant="press"``: the close starts a per-episode random height (PRESS_MIN..PRESS_MAX)
    above the grasp point, the close phase's labels keep descending to it, and the fingers still
    end on the bowl."""
    obs = env.reset_to_init_state(0)
    ex = X.WaypointExpert(SUITE, env.task.name, seed=3, variant="press")
    ex.reset(env)
    assert X.WaypointExpert.PRESS_MIN <= ex.press_start <= X.WaypointExpert.PRESS_MAX
    close = []  # (eef height above the grasp point, z label) during the close
    for _ in range(80):
        a = ex.act(env, obs)
        if ex.phase.name == "close":
            close.append((ex.eef()[2] - ex.grasp_point()[2], ex.clean_action[2]))
        obs, r, done, info = env.step(a)
        if ex.phase.name == "lift" or done:
            break
    assert ex.phase.name == "lift" and len(close) >= 10
    above, label = close[0]
    assert 0.0 < above < ex.press_start + 1e-9, (above, ex.press_start)
    assert label < 0  # descending while the fingers close
    assert close[-1][0] < above - 0.003  # and it got there
    assert G.min_distance(ex.m, ex.d, ex.tg.finger, ex.tg.obj, 0.05) < 0.003


def test_grip_noise_releases_the_close_but_labels_it_closed(env):
    """``grip_noise``: in the first half of the close hold the executed gripper opens for 1-3
    steps at a time while the label stays closed, the hold waits for those steps, and the fingers
    still end on the bowl; out-of-range values are refused."""
    with pytest.raises(ValueError, match="grip_noise"):
        X.WaypointExpert(SUITE, env.task.name, grip_noise=1.0)
    obs = env.reset_to_init_state(0)
    ex = X.WaypointExpert(SUITE, env.task.name, seed=3, variant="press", grip_noise=0.5)
    ex.reset(env)
    close = []  # (executed a[6], label a[6]) during the close
    for _ in range(120):
        a = ex.act(env, obs)
        if ex.phase.name == "close":
            close.append((a[6], ex.clean_action[6]))
        obs, r, done, info = env.step(a)
        if ex.phase.name == "lift" or done:
            break
    assert ex.phase.name == "lift"
    opened = [i for i, (act, lab) in enumerate(close) if act < 0]
    assert opened and ex.releases == len(opened), (opened, ex.releases)
    assert all(lab > 0 for _, lab in close)  # the labels never open
    hold = next(p for p in X.WaypointExpert.PHASES if p.name == "close").hold
    assert len(close) == hold + ex.releases  # the hold waited for each released step
    assert max(opened) < hold // 2 + ex.releases  # releases start in the hold's first half
    assert G.min_distance(ex.m, ex.d, ex.tg.finger, ex.tg.obj, 0.05) < 0.003
    # grip_window / grip_release: releases begin only in those hold steps and last that long
    with pytest.raises(ValueError, match="grip_window"):
        X.WaypointExpert(SUITE, env.task.name, grip_noise=0.5, grip_window=(3, hold))
    obs = env.reset_to_init_state(0)
    ex = X.WaypointExpert(SUITE, env.task.name, seed=3, variant="press", grip_noise=0.5,
                          grip_release=(4, 6), grip_window=(8, 12))
    ex.reset(env)
    runs = []  # (hold count when it began, length) of each release; one may follow another at once
    for _ in range(160):
        t, left = ex.phase_t, ex.release_left
        a = ex.act(env, obs)
        if ex.phase.name == "close" and a[6] < 0:
            if left == 0:
                runs.append([t, 0])
            runs[-1][1] += 1
        obs, r, done, info = env.step(a)
        if ex.phase.name == "lift" or done:
            break
    assert ex.phase.name == "lift" and runs, runs
    assert all(8 <= t0 <= 12 and 4 <= n <= 6 for t0, n in runs), runs


def test_labeler_recovers_from_an_early_close(env):
    """``labeler=True`` (DAgger): the phases follow the state. When the executed actions close the
    gripper during the descent (a policy's typical mistake), the labels go back to "above" (open,
    rise) instead of carrying on as if the grasp had happened; executed faithfully afterwards, the
    labels still finish the task."""
    obs = env.reset_to_init_state(0)
    ex = X.WaypointExpert(SUITE, env.task.name, labeler=True)
    ex.reset(env)
    forced, after = 0, []
    done = False
    for _ in range(env.max_steps):
        label = ex.act(env, obs).copy()
        a = label.copy()
        if ex.phase.name == "descend" and ex.restarts == 0 and forced < 12:
            a[6] = 1.0  # close too early (until the labeler notices)
            forced += 1
        elif forced and len(after) < 3:
            after.append((ex.phase.name, label[2], label[6]))
        obs, r, done, info = env.step(a)
        if done:
            break
    assert 1 <= forced < 12 and ex.restarts >= 1, (forced, ex.restarts)
    assert after[0][0] == "above" and after[0][2] < 0 and after[0][1] > 0, after  # open and rise
    assert done, "the labels, executed, finish the task after the recovery"


def test_labeler_notices_a_dropped_object(env):
    """``labeler=True``: when the executed actions open the gripper during the lift, the object is
    no longer held and the labels go back to "above" with the gripper open; the plain expert, by
    its clock, carries on to the receptacle with nothing in the gripper."""
    out = {}
    for labeler in (False, True):
        obs = env.reset_to_init_state(0)
        ex = X.WaypointExpert(SUITE, env.task.name, labeler=labeler)
        ex.reset(env)
        let_go = 0
        for _ in range(120):
            label = ex.act(env, obs).copy()
            if ex.restarts:
                break
            a = label.copy()
            if ex.phase.name == "lift" or let_go:
                a[6] = -1.0  # let go from the lift on
                let_go += 1
            obs, r, done, info = env.step(a)
        assert let_go > 0
        out[labeler] = (ex.phase.name, ex.restarts, label[6])
    assert out[False][1] == 0 and out[False][0] in ("carry", "lower", "open", "retreat"), out
    assert out[True] == ("above", 1, -1.0), out


def test_rotation_noise_tilts_the_gripper_and_the_labels_turn_it_back(env):
    """``rot_noise``: an OU perturbation of the executed rotation only (the xyz noise draws are
    those of a run without it; the labels stay the expert's), so the approach axis wanders off
    and the labels' rotation grows to turn it back. Bad settings are refused."""
    runs = {}
    for rot in (0.0, 0.3):
        obs = env.reset_to_init_state(0)
        ex = X.WaypointExpert(SUITE, env.task.name, noise=0.2, seed=5, rot_noise=rot)
        ex.reset(env)
        axis0 = G.approach_axis(obs["robot0_eef_quat"])
        executed, labels, tilt = [], [], []
        for _ in range(40):
            a = ex.act(env, obs)
            executed.append(a.copy())
            labels.append(ex.clean_action.copy())
            obs, r, done, info = env.step(a)
            tilt.append(float(G.tilt_deg(axis0, obs["robot0_eef_quat"])))
        runs[rot] = np.array(executed), np.array(labels), np.array(tilt)
    (a0, l0, t0), (a1, l1, t1) = runs[0.0], runs[0.3]
    np.testing.assert_array_equal(a0[:, 3:6], l0[:, 3:6])  # no rotation noise without it
    assert not np.allclose(a1[:, 3:6], l1[:, 3:6])  # executed rotation perturbed ...
    np.testing.assert_array_equal(a1[:, 6], l1[:, 6])  # ... nothing else but the xyz noise
    # the first step starts from the same state: the same xyz noise draw, the same label
    np.testing.assert_array_equal(a0[0, :3] - l0[0, :3], a1[0, :3] - l1[0, :3])
    assert t1.max() > 2 * max(t0.max(), 1.0), (t0.max(), t1.max())
    assert np.abs(l1[:, 3:6]).mean() > 2 * np.abs(l0[:, 3:6]).mean()  # the labels correct it
    with pytest.raises(ValueError, match="rot_noise"):
        X.WaypointExpert(SUITE, env.task.name, rot_noise=-0.1)
    with pytest.raises(ValueError, match="rot_noise_rho"):
        X.WaypointExpert(SUITE, env.task.name, rot_noise=0.1, rot_noise_rho=1.0)


def test_correlated_xyz_noise_persists_and_zero_keeps_the_independent_draws(env):
    """``noise_rho``: the xyz noise as an OU process of stationary std ``noise``: the first draw is
    the independent run's draw scaled by sqrt(1 - rho^2) (same stream, same start state), the
    executed-minus-label offsets are strongly correlated step to step where the independent ones
    are not, and the labels stay the expert's (no noise on rotation or gripper). Bad settings are
    refused."""
    runs = {}
    for rho in (0.0, 0.9):
        obs = env.reset_to_init_state(0)
        ex = X.WaypointExpert(SUITE, env.task.name, noise=0.2, seed=5, noise_rho=rho)
        ex.reset(env)
        executed, labels = [], []
        for _ in range(40):
            a = ex.act(env, obs)
            executed.append(a.copy())
            labels.append(ex.clean_action.copy())
            obs, r, done, info = env.step(a)
        runs[rho] = np.array(executed), np.array(labels)

    def lag1(d):  # pooled over the 3 axes, about 0 (the noise's mean)
        return float((d[1:] * d[:-1]).sum() / (d * d).sum())

    (a0, l0), (a1, l1) = runs[0.0], runs[0.9]
    d0, d1 = a0[:, :3] - l0[:, :3], a1[:, :3] - l1[:, :3]
    free = (np.abs(a0[0, :3]) < 1) & (np.abs(a1[0, :3]) < 1)  # axes the clip to [-1, 1] left alone
    assert free.any()
    np.testing.assert_allclose(d1[0][free], np.sqrt(1 - 0.9 ** 2) * d0[0][free], rtol=1e-6, atol=1e-7)
    assert lag1(d1) > 0.6 > 0.3 > abs(lag1(d0)), (lag1(d0), lag1(d1))
    for a, lab in runs.values():
        np.testing.assert_array_equal(a[:, 3:], lab[:, 3:])
    with pytest.raises(ValueError, match="noise_rho"):
        X.WaypointExpert(SUITE, env.task.name, noise=0.2, noise_rho=1.0)
    with pytest.raises(ValueError, match="noise"):
        X.WaypointExpert(SUITE, env.task.name, noise=-0.1)


@pytest.mark.parametrize("flags", [["--grip-window", "3-20"], ["--grip-release", "x-2"],
                                   ["--grip-release", "3-1"], ["--grip-noise", "1.5"]])
def test_collect_refuses_bad_grip_options_before_writing(tmp_path, flags, capsys):
    """Bad --grip-* values end in an argparse error naming the option, before any file is made."""
    from wasd_sim import collect as C

    with pytest.raises(SystemExit) as e:
        C.main(["--suite", SUITE, "--tasks", "0", "--episodes", "1", "--out", str(tmp_path), *flags])
    assert e.value.code == 2
    assert "grip" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_collect_and_resume(tmp_path):
    import h5py

    from wasd_sim import collect as C

    kw = dict(image_size=128, noise=0.2, init_states=range(3, 10))
    s1 = C.collect_task(SUITE, TASK, episodes=1, out_dir=str(tmp_path), **kw)
    assert s1["demos"] == 1 and s1["attempts"] >= 1
    with h5py.File(s1["file"], "r") as f:
        data = f["data"]
        assert data.attrs["suite"] == SUITE and data.attrs["task_id"] == TASK
        assert "black bowl" in data.attrs["instruction"]
        g = data["demo_0"]
        T = g.attrs["num_samples"]
        assert T > 10
        assert g["actions"].shape == (T, 7) and g["expert_actions"].shape == (T, 7)
        assert g.attrs["init_state_idx"] >= 3  # drawn from the requested pool only
        assert g.attrs["noise"] == 0.2 and g.attrs["rot_noise"] == 0.0
        # noise goes on the executed xyz; the expert's labels stay noise-free; the rest is shared
        a, ea = g["actions"][()], g["expert_actions"][()]
        assert not np.allclose(a[:, :3], ea[:, :3])
        np.testing.assert_array_equal(a[:, 3:], ea[:, 3:])
        assert g["obs/agentview_rgb"].shape == (T, 128, 128, 3)
        assert g["obs/agentview_rgb"].dtype == np.uint8
        assert g["final_obs/agentview_rgb"].shape == (1, 128, 128, 3)
        nxt = C.next_frames(g)
        assert nxt.shape == (T, 128, 128, 3)
        assert g["obs/ee_pos"].shape == (T, 3)
        assert g["obs/gripper_states"].shape == (T, 2)
        assert g["robot_states"].shape == (T, 9)
        assert g["states"].shape[0] == T
        assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
        assert g["geometry/finger_object"].shape == (T,)
        # next frame of step t is the frame of step t+1
        assert np.array_equal(nxt[0], g["obs/agentview_rgb"][1])
    # resume: nothing new is attempted
    s2 = C.collect_task(SUITE, TASK, episodes=1, out_dir=str(tmp_path), **kw)
    assert s2["demos"] == 1 and s2["attempts"] == s1["attempts"]
    with h5py.File(s1["file"], "r") as f:
        assert len([k for k in f["data"] if k.startswith("demo_")]) == 1
    summ = C.summarize(str(tmp_path), SUITE)
    (t,) = summ["tasks"]
    assert (t["task_id"], t["demos"], t["attempts"]) == (TASK, 1, s1["attempts"])
    assert t["noise"] == [0.2] and all(3 <= i < 10 for i in t["init_states"]) and len(t["sha256"]) == 64


def test_collect_candidates_retry_only_init_states_without_a_demo():
    """The collector's order: one pass over the pool (skipping what a resumed log attempted),
    then the retry passes over the init states still without a demo, never one outside."""
    from wasd_sim import collect as C

    attempts = [{"init_state_idx": 0, "success": False}, {"init_state_idx": 1, "success": True}]
    got = list(C._candidates([0, 1, 2], attempts, {1}, retries=2))
    assert got == [(2, 0), (0, 1), (2, 1), (0, 2), (2, 2)]
    attempts.append({"init_state_idx": 0, "success": False, "retry": 1})  # resumed after it
    assert list(C._candidates([0, 1, 2], attempts, {1, 2}, retries=2)) == [(0, 2)]
    assert list(C._candidates([0, 1, 2], [], set(), retries=0)) == [(0, 0), (1, 0), (2, 0)]


def test_collect_retries_a_failed_init_state_with_another_noise_draw(tmp_path, monkeypatch):
    """With ``retries`` a failed init state is tried again (another seed) instead of the
    collection moving past the pool: the first attempt of init state 3 is made to fail (a test
    double that runs no episode), and both demos still come from init states 3-4."""
    from wasd_sim import collect as C

    real, failed = C.XE.run_episode, []

    def fail_first_of_3(env, idx, **kw):
        if idx == 3 and not failed:
            failed.append(idx)
            return {"success": False, "steps": 0}
        return real(env, idx, **kw)

    monkeypatch.setattr(C.XE, "run_episode", fail_first_of_3)
    s = C.collect_task(SUITE, TASK, episodes=2, out_dir=str(tmp_path), image_size=128, noise=0.2,
                       init_states=range(3, 5), retries=1)
    assert s["demos"] == 2 and s["attempts"] == 3 and s["failed"] == [3]
    summ = C.summarize(str(tmp_path), SUITE)
    (t,) = summ["tasks"]
    assert sorted(t["init_states"]) == [3, 4]
    with pytest.raises(ValueError, match="retries"):
        C.collect_task(SUITE, TASK, episodes=1, out_dir=str(tmp_path), retries=-1)


@pytest.mark.parametrize("task", [1, 9])  # bowl on the stove's cook region, wine bottle on the rack's top region
def test_goal_expert_places_on_a_region(task):
    """LIBERO-Goal receptacles that are regions (sites) of a fixture: the geometry resolves the
    fixture's collision geoms and the region's box, and the expert succeeds (init state 0)."""
    from wasd_sim.expert_episodes import run_episode

    env = E.make_env("libero_goal", task, resolution=128)
    try:
        r = run_episode(env, 0, geometry=False)
        tg = G.TaskGeometry.from_env(env)
    finally:
        env.close()
    assert tg.rec_site >= 0 and tg.rec, tg
    assert r["success"], r


def test_goal_tasks_without_an_expert_say_so():
    with pytest.raises(NotImplementedError, match="no scripted expert yet"):
        X.expert_for("libero_goal", "stack_the_bowls_in_the_sink")  # not a LIBERO-Goal task


@pytest.mark.parametrize("task, expert, noisy, refused", [
    (0, "DrawerExpert", (1, 1), {"grip_noise": 0.1}),  # the drawer past LIBERO's Open() threshold
    (5, "PlatePushExpert", (2, 2), {"rot_noise": 0.1}),  # the plate on the table's region
    (7, "StoveKnobExpert", (1, 3), {"rot_noise": 0.1}),  # the knob past 0.5 rad
    (3, "DrawerBowlExpert", (2, 2), {"noise_rho": 0.5}),  # bowl pushed, top drawer opened, bowl in its tray
])
def test_goal_expert_of_a_task_that_is_not_pick_and_place(task, expert, noisy, refused):
    """``expert_for`` gives these LIBERO-Goal tasks their own expert of ``wasd_sim.goal_experts``;
    it succeeds from init state 0 and, with xyz noise, from another, and refuses options it does
    not model."""
    from wasd_sim import goal_experts
    from wasd_sim.expert_episodes import run_episode

    env = E.make_env("libero_goal", task, resolution=128)
    try:
        assert isinstance(X.expert_for("libero_goal", env.task.name), getattr(goal_experts, expert))
        r = run_episode(env, 0, geometry=False)
        assert r["success"], r
        episode, seed = noisy
        assert run_episode(env, episode, noise=0.2, seed=seed, geometry=False)["success"]
        name = env.task.name
    finally:
        env.close()
    with pytest.raises(ValueError, match="only independent xyz noise"):
        X.expert_for("libero_goal", name, **refused)
    with pytest.raises(ValueError, match="libero_goal"):
        getattr(goal_experts, expert)("libero_spatial", name)


def test_goal_region_of_the_table_has_a_site_and_no_geoms():
    """``push_the_plate_to_the_front_of_the_stove``: the receptacle is a region of the table (no
    object or fixture of the scene), so the geometry keeps its site and no receptacle geoms."""
    env = E.make_env("libero_goal", 5, resolution=128)
    try:
        env.reset_to_init_state(0)
        tg = G.TaskGeometry.from_env(env)
    finally:
        env.close()
    assert tg.receptacle_name == "main_table_stove_front_region"
    assert tg.rec_site >= 0 and tg.rec == [] and tg.rec_body is None and tg.obj


def test_stall_watch_reports_a_hand_that_stopped():
    """The goal experts end a phase whose target lies past a surface when the hand stops: less
    than a millimetre of motion over 5 steps, never before the phase's 8th step."""
    from wasd_sim.goal_experts import _StallWatch

    w = _StallWatch()
    moving = [w.stopped(np.array([0.01 * k, 0.0, 1.0])) for k in range(20)]
    assert not any(moving)
    w.clear()
    still = [w.stopped(np.array([0.0, 0.0, 1.0 + 1e-5 * k])) for k in range(10)]
    assert still == [False] * 7 + [True] * 3  # still from the start, reported from step 8 on

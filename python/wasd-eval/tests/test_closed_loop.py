"""Closed loop on LIBERO with the tiny fixture model (needs wasd-sim and the `wasd` module)."""
import json
from pathlib import Path

import numpy as np
import pytest

wasd = pytest.importorskip("wasd")
E = pytest.importorskip("wasd_sim.env")

from wasd_eval import run as W  # noqa: E402
from wasd_eval.configs import load_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
SUITE, TASK, STEPS = "libero_spatial", 0, 20


@pytest.fixture(scope="module")
def env():
    e = E.make_env(SUITE, TASK)
    yield e
    e.close()


def test_lossless_closed_loop(env):
    """The same episode under AR and under exact-verification speculative decoding: identical
    actions at every step (so identical trajectories), with fewer target passes."""
    res = {}
    for c in ("tiny-ar", "tiny-exact-tree"):
        info = load_config(ROOT / "configs" / f"{c}.toml")
        policy = wasd.Policy.from_config(str(info.path))
        res[c] = W.run_episode(env, policy, info, episode=3, max_steps=STEPS, record_actions=True)
    ar, spec = res["tiny-ar"], res["tiny-exact-tree"]
    assert ar.record["error"] is None and spec.record["error"] is None
    assert len(ar.actions) == len(spec.actions) == STEPS
    assert ar.actions == spec.actions  # bit-identical float32 actions
    assert ar.record["actions_sha256"] == spec.record["actions_sha256"]
    assert ar.record["tokens_sha256"] == spec.record["tokens_sha256"]
    assert ar.record["min_finger_object_m"] == spec.record["min_finger_object_m"]
    assert ar.record["max_gripper_tilt_deg"] == spec.record["max_gripper_tilt_deg"] >= 0.0
    assert ar.record["accepted_length"] == 1.0 and spec.record["accepted_length"] > 1.0
    assert spec.record["target_passes_per_action"] < ar.record["target_passes_per_action"]
    json.dumps(ar.record)  # serializable as is


def test_run_resume_and_report(tmp_path):
    """The CLI: two configs, one short episode; a rerun skips both; the report renders."""
    out = tmp_path / "r.jsonl"
    args = ["--suites", SUITE, "--tasks", str(TASK), "--episodes", "0", "--max-steps", "5",
            "--configs", str(ROOT / "configs" / "tiny-ar.toml"), str(ROOT / "configs" / "tiny-exact-tree.toml"),
            "--out", str(out), "--no-progress"]
    W.main(args)
    recs = W.read_records(out)
    assert [r["config"] for r in recs] == ["tiny-ar", "tiny-exact-tree"]
    assert all(r["steps"] == 5 and r["max_steps"] == 5 for r in recs)
    assert recs[0]["actions_sha256"] == recs[1]["actions_sha256"]
    # torn write, then resume: nothing is re-run, the torn line is dropped
    with open(out, "a") as f:
        f.write('{"format": "wasd-eval/1", "suite"')
    W.main(args)
    assert len(W.read_records(out)) == 2 and out.read_text().endswith("\n")
    from wasd_eval import report as R

    R.main([str(out), "--out", str(tmp_path / "report.md"), "--png", str(tmp_path / "p.png")])
    md = (tmp_path / "report.md").read_text()
    assert "tiny-exact-tree" in md and "1/1" in md
    lossless = md.split("## Lossless check")[1].split("## Model hashes")[0]
    assert "(`tiny-exact-tree`) | WA AR (`tiny-ar`) | 1 | 1/1 | 1/1 |" in lossless


def test_episode_does_not_depend_on_the_episode_before(tmp_path):
    """An episode's record is the same whether it runs first or after another episode of its task
    (sharded and resumed runs reorder episodes). Needs a model whose actions follow the image: the
    bundled LIBERO-Spatial AR target. With one env reused across episodes this failed (found with an
    earlier target, S3): task 4, init state 46 gave other actions after init state 45 (within 40
    steps) than alone."""
    cfg = ROOT / "configs" / "libero-spatial-ar.toml"
    recs = {}
    for name, episodes in (("pair", "45-46"), ("alone", "46")):
        out = tmp_path / f"{name}.jsonl"
        W.main(["--suites", SUITE, "--tasks", "4", "--episodes", episodes, "--max-steps", "40",
                "--configs", str(cfg), "--out", str(out), "--no-progress"])
        recs[name] = {r["episode"]: r for r in W.read_records(out)}
    assert recs["pair"][45]["actions_sha256"] != recs["pair"][46]["actions_sha256"]  # image-driven
    for key in ("actions_sha256", "tokens_sha256", "min_finger_object_m", "steps"):
        assert recs["pair"][46][key] == recs["alone"][46][key], key



class RollingPolicyDouble:
    """Test double of ``wasd.Policy``: holds still and rolls the gripper at a constant rate."""

    is_lossless = True
    STAGES = dict.fromkeys(W.STAGES, 0.0)

    def reset(self):
        pass

    def act(self, img, instruction, step=0):
        a = [0.0, 0.0, 0.0, 0.3, -0.2, 0.0, 1.0]
        return a, {"time_us": self.STAGES, "target_passes": 7, "rounds": 0, "accepted_tokens": 0,
                   "drafter_passes": 0, "skipped_rounds": 0, "filled_tokens": 0, "tokens": [0] * 7}


def test_hold_tilt_diagnostic_turns_the_gripper_back_down(env):
    """``--diagnostic-hold-tilt`` replaces the executed roll/pitch rates by the expert's controller
    toward a straight-down approach axis: a policy that keeps rolling tilts the gripper by tens of
    degrees on its own and stays within a few degrees of its start under the override."""
    info = load_config(ROOT / "configs" / "tiny-ar.toml")
    tilt = {}
    for override in (None, "hold-tilt", "hold-start-tilt"):
        r = W.run_episode(env, RollingPolicyDouble(), info, episode=0, max_steps=30, override=override).record
        assert r["error"] is None and r["executed_action_override"] == override
        tilt[override] = r["max_gripper_tilt_deg"]
    assert tilt["hold-tilt"] < 8.0 and tilt["hold-start-tilt"] < 8.0 and tilt[None] > 30.0, tilt
    with pytest.raises(ValueError, match="unknown executed-action override"):
        W.run_episode(env, RollingPolicyDouble(), info, episode=0, max_steps=1, override="hold")



class ChatteringPolicyDouble(RollingPolicyDouble):
    """Test double of ``wasd.Policy``: z full up / full down and the gripper open / closed, flipping
    every step (the chatter seen in the S3 DAgger rollouts, the ema experiment in docs/RESULTS.md)."""

    def act(self, img, instruction, step=0):
        a, s = super().act(img, instruction, step)
        return [0.0, 0.0, 1.0 if step % 2 == 0 else -1.0, 0.0, 0.0, 0.0, float(step % 2)], s


def test_chatter_is_counted_and_the_action_filter_is_recorded(env):
    """Every record counts the policy's full-scale z reversals and gripper flips (before any
    override, so the same with and without ``filter:grip=3,xyz=0.5``), and the record names the
    override it ran with; a bad filter is refused."""
    info = load_config(ROOT / "configs" / "tiny-ar.toml")
    for override in (None, "filter:grip=3,xyz=0.5"):
        r = W.run_episode(env, ChatteringPolicyDouble(), info, episode=0, max_steps=12, override=override).record
        assert r["error"] is None and r["executed_action_override"] == override
        assert r["policy_z_reversals"] == 11 and r["policy_gripper_flips"] == 11
    with pytest.raises(ValueError, match="action filter"):
        W.run_episode(env, ChatteringPolicyDouble(), info, episode=0, max_steps=1, override="filter:grip=0")

def test_hold_tilt_runs_are_recorded_reported_and_never_mixed_with_plain_runs(tmp_path):
    """The CLI flag: the records say so, the report says it is a diagnostic, and a results file of
    plain runs refuses a diagnostic run (and the other way round) without appending anything."""
    base = ["--suites", SUITE, "--tasks", str(TASK), "--episodes", "0", "--max-steps", "3",
            "--configs", str(ROOT / "configs" / "tiny-ar.toml"), "--no-progress"]
    plain, diag = tmp_path / "plain.jsonl", tmp_path / "diag.jsonl"
    W.main(base + ["--out", str(plain)])
    W.main(base + ["--out", str(diag), "--diagnostic-hold-tilt"])
    (p,), (d,) = W.read_records(plain), W.read_records(diag)
    assert p["executed_action_override"] is None and d["executed_action_override"] == "hold-tilt"
    for out, flag in ((plain, ["--diagnostic-hold-tilt"]), (diag, [])):
        with pytest.raises(SystemExit, match="executed_action_override"):
            W.main(base + ["--out", str(out)] + flag)
    assert len(W.read_records(plain)) == len(W.read_records(diag)) == 1
    from wasd_eval import report as R

    R.main([str(diag), "--out", str(tmp_path / "d.md")])
    assert "**Diagnostic run**: 1 of 1 episodes" in (tmp_path / "d.md").read_text()
    R.main([str(plain), "--out", str(tmp_path / "p.md")])
    assert "Diagnostic" not in (tmp_path / "p.md").read_text()


class _StateSpy:
    """A real policy, recording the ``proprio`` each ``act`` got (None: none passed)."""

    def __init__(self, policy):
        self._p, self.seen = policy, []

    def __getattr__(self, name):
        return getattr(self._p, name)

    def act(self, img, instruction, step=0, **kw):
        self.seen.append(kw.get("proprio"))
        return self._p.act(img, instruction, step=step, **kw)


def test_a_proprio_target_gets_the_gripper_qpos_in_closed_loop(env, tmp_path):
    """fixtures/tiny-proprio (gripper_qpos [2]) driven in the simulator: every query carries the
    robot0_gripper_qpos of the observation it acts on; a target without proprio gets none."""
    cfg = tmp_path / "proprio.toml"
    cfg.write_text(f'name = "proprio AR"\n[target]\ndir = "{ROOT / "fixtures" / "tiny-proprio"}"\n')
    info = load_config(cfg)
    spy = _StateSpy(wasd.Policy.from_config(str(cfg)))
    assert spy.proprio_dim == 2
    r = W.run_episode(env, spy, info, episode=0, max_steps=5).record
    assert r["error"] is None and r["steps"] == 5 and len(spy.seen) == 5
    first = env.reset_to_init_state(0)["robot0_gripper_qpos"]
    assert all(s is not None and s.dtype == np.float32 and s.shape == (2,) for s in spy.seen)
    np.testing.assert_allclose(spy.seen[0], first, rtol=1e-6, atol=1e-7)
    plain = _StateSpy(wasd.Policy.from_config(str(ROOT / "configs" / "tiny-ar.toml")))
    assert W.run_episode(env, plain, load_config(ROOT / "configs" / "tiny-ar.toml"), episode=0,
                         max_steps=2).record["error"] is None
    assert plain.seen == [None, None]

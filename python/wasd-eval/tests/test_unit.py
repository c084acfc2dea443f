"""Evaluator pieces that need neither the simulator nor the bindings."""
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from wasd_eval import report as R
from wasd_eval import run as W
from wasd_eval.configs import load_config, model_dir_hash

ROOT = Path(__file__).resolve().parents[3]


def test_libero_action_matches_rust_convention():
    a = W.libero_action([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.996])
    assert a[6] == -1.0 and a.dtype == np.float64 and np.allclose(a[:6], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    assert W.libero_action([0] * 6 + [0.0])[6] == 1.0
    assert W.libero_action([0] * 6 + [0.5])[6] == 0.0



def test_action_filter_hysteresis_and_moving_average():
    """grip=3: a request for the other gripper state is executed on its third consecutive step, a
    one- or two-step blip never; xyz=0.5: each executed translation is the mean of the new command
    and the previous executed one; rotation passes through; reset() forgets the episode."""
    f = W.ActionFilter.parse("grip=3,xyz=0.5")
    assert f.name == "filter:grip=3,xyz=0.5" and W.ActionFilter.parse(f.name).name == f.name
    grips = [-1, 1, -1, 1, 1, -1, 1, 1, 1, 1, -1, -1, -1]
    want = [-1, -1, -1, -1, -1, -1, -1, -1, 1, 1, 1, 1, -1]
    zs = [1.0, -1.0, 1.0, -1.0]
    got, got_z = [], []
    for t, g in enumerate(grips):
        out = f(np.array([0.0, 0.0, zs[t % 4], 0.25, -0.5, 0.125, g], dtype=np.float64))
        got.append(out[6])
        got_z.append(out[2])
        assert np.allclose(out[3:6], [0.25, -0.5, 0.125])
    assert got == want
    assert got_z[:4] == [1.0, 0.0, 0.5, -0.25]  # y = 0.5 a + 0.5 y_prev
    assert max(abs(z) for z in got_z[1:]) < 1.0  # full-scale reversals are damped
    f.reset()
    assert f(np.array([0, 0, -1.0, 0, 0, 0, 1.0]))[[2, 6]].tolist() == [-1.0, 1.0]


def test_action_filter_close_hold():
    """close_hold=3: the step the executed gripper turns to close and the 2 after it execute no
    motion and a closed gripper whatever the policy asks (an open request included); then the
    policy's own commands again; a close that continues does not start another hold, a new close
    after an open does; reset() forgets a hold in progress. The name keeps the old form at 0."""
    f = W.ActionFilter.parse("close_hold=3")
    assert f.name == "filter:grip=1,xyz=1,close_hold=3" and W.ActionFilter.parse(f.name).name == f.name
    assert W.ActionFilter.parse("grip=2,close_hold=0").name == "filter:grip=2,xyz=1"
    move = [0.5, -0.25, 1.0, 0.1, -0.1, 0.2]
    grips = [-1, 1, -1, 1, 1, 1, -1, 1, 1, 1]
    held = [False, True, True, True, False, False, False, True, True, True]
    want_g = [-1, 1, 1, 1, 1, 1, -1, 1, 1, 1]
    for t, g in enumerate(grips):
        out = f(np.array(move + [g], dtype=np.float64))
        assert out[6] == want_g[t], t
        assert np.array_equal(out[:6], np.zeros(6) if held[t] else np.array(move)), t
    f.reset()
    assert np.array_equal(f(np.array(move + [-1.0])), np.array(move + [-1.0]))
    g = W.ActionFilter(close_hold=5)
    g(np.array(move + [1.0]))
    g.reset()
    assert np.array_equal(g(np.array(move + [-1.0])), np.array(move + [-1.0]))  # no hold carried over
    for bad in ("close_hold=-1", "close_hold=1.5", "close_hold=x"):
        with pytest.raises(ValueError, match="action filter"):
            W.ActionFilter.parse(bad)


def test_chatter_counts_full_scale_reversals_and_gripper_flips():
    z = [1.0, -1.0, 0.3, -1.0, 0.9, 0.9, -0.6]  # reversals at steps 1, 4, 6 (0.3 is not full scale)
    g = [-1, -1, 1, 1, -1, -1, -1]  # flips at steps 2 and 4
    a = np.zeros((7, 7))
    a[:, 2], a[:, 6] = z, g
    assert W.chatter_counts(a) == (3, 2, 6)
    assert W.chatter_counts([]) == (0, 0, 0) and W.chatter_counts(a[:1]) == (0, 0, 0)

def test_action_filter_identity_and_bad_specs():
    ident = W.ActionFilter()  # grip=1, xyz=1: the policy's own actions
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.r_[rng.uniform(-1, 1, 6), rng.choice([-1.0, 1.0])]
        assert np.array_equal(ident(a), a)
    assert W.resolve_override(None) is None and W.resolve_override("hold-tilt") is None
    assert W.resolve_override("filter:grip=2").name == "filter:grip=2,xyz=1"
    for bad in ("", "grip", "grip=0", "grip=1.5", "xyz=0", "xyz=1.5", "xyz=nan", "grip=2,grip=3",
                "speed=2", "grip=two"):
        with pytest.raises(ValueError, match="action filter"):
            W.ActionFilter.parse(bad)
    with pytest.raises(ValueError, match="unknown executed-action override"):
        W.resolve_override("smooth")
    with pytest.raises(SystemExit):  # argparse refuses before any env or policy is made
        W.main(["--configs", "x.toml", "--out", "x.jsonl", "--diagnostic-action-filter", "grip=0"])
    with pytest.raises(SystemExit):
        W.main(["--configs", "x.toml", "--out", "x.jsonl", "--diagnostic-action-filter", "grip=2",
                "--diagnostic-hold-tilt"])

def test_parse_ids_shard_plan():
    assert W.parse_ids("0-3,7") == [0, 1, 2, 3, 7]
    assert W.parse_ids("all", 3) == [0, 1, 2]
    assert W.parse_shard("1/4") == (1, 4)
    with pytest.raises(ValueError):
        W.parse_shard("4/4")
    full = W.plan(["a", "b"], "0-1", [0, 1, 2])
    assert len(full) == 12
    shards = [W.plan(["a", "b"], "0-1", [0, 1, 2], (i, 5)) for i in range(5)]
    assert sorted(g for s in shards for g in s) == sorted(full)
    assert all(set(x).isdisjoint(y) for i, x in enumerate(shards) for y in shards[i + 1:])


def test_read_records_skips_torn_line_and_repair(tmp_path):
    p = tmp_path / "r.jsonl"
    good = {"format": W.FORMAT, "suite": "s", "task": 0, "episode": 1, "config": "c", "max_steps": 5}
    p.write_text(json.dumps(good) + "\n" + '{"format": "wasd-eval/1", "sui')
    assert [W.episode_key(r) for r in W.read_records(p)] == [("s", 0, 1, "c", 5)]
    W.repair_tail(p)
    assert p.read_text() == json.dumps(good) + "\n"
    W.repair_tail(p)  # idempotent
    assert len(W.read_records(p)) == 1


def test_read_records_reads_gzip_compressed_records(tmp_path):
    """Committed records too large to keep plain are kept as ``.jsonl.gz``; they read the same."""
    import gzip

    good = {"format": W.FORMAT, "suite": "s", "task": 0, "episode": 1, "config": "c", "max_steps": 5}
    other = {"format": "not-wasd", "task": 3}
    text = json.dumps(good) + "\n" + json.dumps(other) + "\n"
    (tmp_path / "r.jsonl").write_text(text)
    with gzip.open(tmp_path / "r.jsonl.gz", "wt", encoding="utf-8") as f:
        f.write(text)
    assert W.read_records(tmp_path / "r.jsonl.gz") == W.read_records(tmp_path / "r.jsonl") == [good]


def test_config_info_and_hashes():
    ar = load_config(ROOT / "configs" / "tiny-ar.toml")
    tree = load_config(ROOT / "configs" / "tiny-exact-tree.toml")
    rho = load_config(ROOT / "configs" / "tiny-rho10-tree.toml")
    assert ar.id == "tiny-ar" and ar.autoregressive and ar.rho is None and ar.name == "WA AR"
    assert not tree.autoregressive and tree.rho == 0.0 and rho.rho == 10.0
    assert ar.model_hashes["target"] == tree.model_hashes["target"] == model_dir_hash(ROOT / "fixtures" / "tiny")
    assert set(tree.model_hashes) == {"target", "drafter"} and len(tree.model_hashes["drafter"]) == 64
    assert tree.model_hashes["drafter"] != tree.model_hashes["target"]


def fake(config, success, dmin, lat, acc, rounds, ep, suite="libero_spatial", **kw):
    r = {
        "format": W.FORMAT, "suite": suite, "task": 0, "episode": ep, "config": config,
        "config_name": config.upper(), "config_path": f"/x/{config}.toml", "max_steps": 10,
        "world_bias": "onnx", "drafter": {"kind": "none" if config == "ar" else "eagle", "shape": "tree"},
        "verifier": kw.get("verifier", {"kind": "exact"}), "autoregressive": config == "ar",
        "rho": None if config == "ar" else kw.get("rho", 0.0), "lossless": kw.get("lossless", True),
        "model_hashes": {"target": "ab" * 32}, "success": success, "steps": 10, "error": None,
        "min_finger_object_m": dmin, "min_finger_receptacle_m": None,
        "latency_ms": {"n": 10, "sum": 10 * lat}, "latency_ms_steps": [lat] * 10, "actions": 10,
        "rounds": rounds, "accepted_tokens": acc, "target_passes": 10 * (1 + rounds),
        "actions_sha256": kw.get("h", f"h{ep}"), "command": "python -m wasd_eval.run ...",
    }
    return r


def test_report_numbers(tmp_path):
    recs = []
    for ep in range(4):
        recs.append(fake("ar", ep == 0, [0.5, 0.015, 0.025, 0.035][ep], 20.0, 0, 60, ep))
        recs.append(fake("spec", ep == 0, [0.5, 0.015, 0.005, 0.5][ep], 10.0, 50, 10, ep))
        recs.append(fake("rho10", ep < 2, 0.5, 8.0, 55, 10, ep, rho=10.0, lossless=False,
                         verifier={"kind": "rho", "rho": 10}, h=f"x{ep}"))
    d = R.Data(recs)
    assert d.baseline == "ar"
    ar, spec, rho = (d.row("libero_spatial", c) for c in ("ar", "spec", "rho10"))
    assert ar["success"] == 25.0 and rho["success"] == 50.0
    # NCF among the 3 failed AR episodes: min distances 1.5, 2.5, 3.5 cm
    assert [ar["ncf"][cm] for cm in (1, 2, 3, 4)] == [0.0, pytest.approx(100 / 3), pytest.approx(200 / 3), 100.0]
    assert spec["ncf"][1] == pytest.approx(100 / 3) and spec["ncf"][2] == pytest.approx(200 / 3)
    assert ar["accepted_length"] == 1.0 and spec["accepted_length"] == 6.0
    assert ar["speedup"] == 1.0 and spec["speedup"] == 2.0 and rho["speedup"] == 2.5
    assert spec["same"] == (4, 4) and rho["same"] == (0, 4)
    out = tmp_path / "report.md"
    png = tmp_path / "plot.png"
    jl = tmp_path / "r.jsonl"
    jl.write_text("".join(json.dumps(r) + "\n" for r in recs))
    R.main([str(jl), "--out", str(out), "--png", str(png)])
    md = out.read_text()
    for needle in ("## Main table", "## rho sweep", "NCF@4cm", "## Ablation", "## Model hashes",
                   "ab" * 32, "python -m wasd_eval.run ...", "wasd_eval.report", "2.00x", "plot.png"):
        assert needle in md, needle
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"


def test_speedups_compare_latencies_of_the_same_run_only():
    recs = []
    for ep in range(2):
        recs.append(fake("ar", True, 0.5, 20.0, 0, 60, ep))
        spec = fake("spec", True, 0.5, 10.0, 50, 10, ep)
        spec["command"] = "python -m wasd_eval.run --configs spec.toml"  # another run, another load
        recs.append(spec)
    d = R.Data(recs)
    assert d.row("libero_spatial", "spec")["speedup"] is None
    recs[-1]["command"] = recs[0]["command"]  # episode 1 ran beside its AR run
    assert R.Data(recs).row("libero_spatial", "spec")["speedup"] == 2.0


def test_an_ar_config_with_prefill_reuse_is_never_a_baseline_or_a_lossless_reference():
    """Prefill reuse approximates the target: its AR run is compared with the plain AR run, never
    used as one, even when it comes first in the files."""
    recs = []
    for ep in range(2):
        reuse = fake("ar-reuse", True, 0.5, 10.0, 0, 60, ep, lossless=False)
        reuse["prefill_reuse"] = {"threshold": 0.99, "max_age": 8}
        reuse["autoregressive"], reuse["drafter"] = True, {"kind": "none"}
        ar = fake("ar", True, 0.5, 20.0, 0, 60, ep)
        exact = fake("exact", True, 0.5, 15.0, 40, 10, ep)
        recs += [reuse, ar, exact]
    d = R.Data(recs)
    assert d.baseline_for == {"libero_spatial": "ar"}
    assert d.row("libero_spatial", "ar-reuse")["speedup"] == 2.0
    assert d.lossless_reference("libero_spatial", "exact") == "ar"


def test_lossless_check_pairs_each_exact_config_with_the_ar_run_of_its_own_target(tmp_path):
    """The plain AR target is the speedup baseline; WA-SpecDec exact must be checked against WA AR
    (same target and world-bias files), not against the plain AR; a changed episode is counted; a
    lossy config and a lossless one with no AR run of its target are reported as such."""
    wa, plain, other = "cd" * 32, "ab" * 32, "ef" * 32
    recs = []
    for ep in range(3):
        ar = fake("ar", False, 0.5, 20.0, 0, 60, ep, h=f"p{ep}")
        ar["world_bias"] = "none"
        wa_ar = fake("wa-ar", False, 0.5, 25.0, 0, 60, ep, h=f"w{ep}")
        wa_ar["autoregressive"], wa_ar["model_hashes"], wa_ar["tokens_sha256"] = True, {"target": wa}, f"t{ep}"
        # episode 2's actions differ from WA AR's: a broken "lossless" verifier
        ex = fake("wa-exact", False, 0.5, 22.0, 40, 10, ep, h=f"w{ep}" if ep < 2 else "bad")
        ex["model_hashes"], ex["tokens_sha256"] = {"target": wa, "drafter": "00" * 32}, f"t{ep}" if ep < 2 else "bad"
        lone = fake("lone-exact", False, 0.5, 22.0, 40, 10, ep)
        lone["model_hashes"] = {"target": other}
        rho = fake("wa-rho10", False, 0.5, 22.0, 40, 10, ep, lossless=False, rho=10.0, h=f"w{ep}")
        rho["model_hashes"] = {"target": wa}
        recs += [ar, wa_ar, ex, lone, rho]
    d = R.Data(recs)
    assert d.baseline_for == {"libero_spatial": "ar"}
    assert d.row("libero_spatial", "wa-exact")["same"] == (0, 3)  # vs the plain AR baseline
    assert d.lossless_reference("libero_spatial", "wa-exact") == "wa-ar"
    assert d.lossless_check("libero_spatial", "wa-exact") == ("wa-ar", 3, 2, 2)
    assert d.lossless_reference("libero_spatial", "lone-exact") is None
    assert d.lossless_check("libero_spatial", "wa-rho10") is None  # lossy: not checked
    assert d.lossless_check("libero_spatial", "wa-ar") is None  # AR itself
    jl = tmp_path / "r.jsonl"
    jl.write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = tmp_path / "report.md"
    R.main([str(jl), "--out", str(out)])
    md = out.read_text()
    sec = md.split("## Lossless check")[1].split("## Model hashes")[0]
    assert "| libero_spatial | WA-EXACT (`wa-exact`) | WA-AR (`wa-ar`) | 3 | 2/3 | 2/3 |" in sec
    assert "LONE-EXACT (`lone-exact`) | none in these files |" in sec
    assert "wa-rho10" not in sec


def test_dedup_last_wins():
    a = fake("ar", False, 0.5, 1.0, 0, 6, 0)
    b = dict(a, success=True)
    assert R.dedup([a, b]) == [b]
    assert math.isinf(R.min_contact(dict(a, min_finger_object_m=None)))


def test_suite_prefixed_configs_group_into_methods_with_per_suite_baselines(tmp_path):
    recs = []
    for suite, lat_ar, lat_sp in (("libero_object", 20.0, 10.0), ("libero_spatial", 30.0, 10.0)):
        short = suite.replace("_", "-")
        for ep in range(2):
            ar = fake(f"{short}-ar", ep == 0, 0.5, lat_ar, 0, 60, ep, suite=suite)
            ar["autoregressive"], ar["world_bias"], ar["config_name"] = True, "none", f"LIBERO-{suite[7:].title()} AR"
            sp = fake(f"{short}-wa-specdec-rho10", True, 0.5, lat_sp, 50, 10, ep, suite=suite, rho=10.0,
                      lossless=False, verifier={"kind": "rho", "rho": 10})
            sp["config_name"] = f"LIBERO-{suite[7:].title()} WA-SpecDec rho=10"
            recs += [ar, sp]
    d = R.Data(recs)
    assert list(d.methods) == ["ar", "wa-specdec-rho10"]
    assert d.baseline_for == {"libero_object": "libero-object-ar", "libero_spatial": "libero-spatial-ar"}
    assert d.row("libero_object", "libero-object-wa-specdec-rho10")["speedup"] == 2.0
    assert d.row("libero_spatial", "libero-spatial-wa-specdec-rho10")["speedup"] == 3.0
    assert d.mean_over_suites("wa-specdec-rho10", "speedup") == 2.5
    assert d.mean_over_suites("ar", "success") == 50.0
    assert R.method_name(recs[1]) == "WA-SpecDec rho=10"
    jl = tmp_path / "r.jsonl"
    jl.write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = tmp_path / "report.md"
    R.main([str(jl), "--out", str(out)])
    md = out.read_text()
    assert "WA-SpecDec rho=10 (`wa-specdec-rho10`) | 2 |" in md  # ablation row over both suites
    assert "100.0 / 6.00 / 2.50x" in md  # rho sweep: success / accepted length / speedup


def _timed_job(tmp_path, key, seconds, rc=0):
    """A child that logs its start and end times, sleeps, and exits with ``rc``."""
    import sys

    code = ("import sys, time; print(time.time()); sys.stdout.flush(); time.sleep(%r); print(time.time()); "
            "sys.exit(%d)" % (seconds, rc))
    return key, [sys.executable, "-c", code], tmp_path / f"task{key}.log"


def test_dagger_pool_starts_the_next_job_when_any_ends_never_more_than_procs(tmp_path):
    """``wasd_eval.dagger --tasks ... --procs 2`` runs its children through ``run_pool``: with one
    slow job first, the three quick ones go through the other slot while it runs (an oldest-first
    wait would hold them back), never more than two run at once, and each exit status is kept."""
    from wasd_eval.dagger import run_pool

    jobs = [_timed_job(tmp_path, 0, 3.0)] + [_timed_job(tmp_path, k, 0.1, rc=k % 2) for k in (1, 2, 3)]
    rcs = run_pool(jobs, procs=2, poll_s=0.02)
    assert rcs == {0: 0, 1: 1, 2: 0, 3: 1}
    def times(k):
        return [float(x) for line in (tmp_path / f"task{k}.log").read_text().splitlines()
                if not line.startswith("== ") for x in line.split()]

    span = {k: times(k) for k in rcs}
    assert span[3][0] < span[0][1]  # the last quick job started while the slow first one ran
    for t in [s for s, _ in span.values()]:
        assert sum(1 for s, e in span.values() if s <= t < e) <= 2
    with pytest.raises(ValueError, match="procs"):
        run_pool(jobs, procs=0)


def test_dagger_pool_appends_to_the_logs_of_a_resumed_round(tmp_path):
    """A second call (a resumed round) appends to each task's log after a header naming the
    command, so the first run's lines survive."""
    from wasd_eval.dagger import run_pool

    job = _timed_job(tmp_path, 0, 0.0)
    run_pool([job], procs=1, poll_s=0.01)
    run_pool([job], procs=1, poll_s=0.01)
    lines = (tmp_path / "task0.log").read_text().splitlines()
    assert [line.startswith("== ") for line in lines] == [True, False, False, True, False, False]
    assert sys.executable in lines[0]


class _RecordingPolicy:
    """A policy double: records the keyword arguments of every ``act``."""

    def __init__(self, dim=None, name=None):
        if dim is not None:
            self.proprio_dim, self.proprio_name = dim, name
        self.calls = []

    def reset(self):
        pass

    def act(self, img, instruction, step=0, **kw):
        self.calls.append(kw)
        return np.zeros(7, np.float32), {}


def test_proprio_is_passed_only_to_policies_that_declare_it():
    """Older wheels (no ``proprio_dim``) and targets without proprio get the call as before, and
    the state is not read; a gripper_qpos target gets float32 [2]."""
    from wasd_eval import replay as RP

    def unread():
        raise AssertionError("the state must not be read")

    assert W.proprio_kwargs(_RecordingPolicy(), unread) == {}
    old = _RecordingPolicy()
    old.proprio_dim = None  # a wheel that knows proprio, a target without it
    assert W.proprio_kwargs(old, unread) == {}
    p = _RecordingPolicy(2, "gripper_qpos")
    kw = W.proprio_kwargs(p, lambda: [0.039, -0.039])
    assert kw["proprio"].dtype == np.float32 and kw["proprio"].tolist() == pytest.approx([0.039, -0.039])
    assert W.proprio_kwargs(p, np.array([[0.01, -0.01]]))["proprio"].shape == (2,)
    with pytest.raises(ValueError, match="3 values"):
        W.proprio_kwargs(p, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="feeds only gripper_qpos"):
        W.proprio_kwargs(_RecordingPolicy(7, "joint_pos"), [0.0] * 7)
    # open-loop replay: the demo's obs/gripper_states row t with frame t
    frames = np.zeros((3, 4, 4, 3), np.uint8)
    states = np.array([[0.04, -0.04], [0.03, -0.03], [0.02, -0.02]])
    RP.replay_demo(p, frames, "x", states=lambda: states)
    np.testing.assert_allclose(np.stack([c["proprio"] for c in p.calls]), states, rtol=1e-6)
    plain = _RecordingPolicy()
    RP.replay_demo(plain, frames, "x", states=unread)
    assert plain.calls == [{}, {}, {}]
    with pytest.raises(ValueError, match="no obs/gripper_states"):
        RP.replay_demo(_RecordingPolicy(2, "gripper_qpos"), frames, "x")


def test_diagnostics_help_and_unknown_command_print_the_usage(capsys):
    from wasd_eval import diagnostics
    assert diagnostics.main(["--help"]) == 0
    assert "python -m wasd_eval.diagnostics grasps" in capsys.readouterr().out
    assert diagnostics.main(["no-such-command"]) == 2
    captured = capsys.readouterr()
    assert "unknown command 'no-such-command'" in captured.err
    assert diagnostics.main([]) == 2


def test_failure_modes_split_failed_episodes_by_how_far_they_got():
    def ep(success, finger_object, object_receptacle):
        return {"success": success, "min_finger_object_m": finger_object,
                "min_object_receptacle_m": object_receptacle}
    rs = [ep(True, 0.0, 0.0),                       # success: not counted
          ep(False, 0.03, 0.20),                    # never within 1 cm of the object
          ep(False, 0.002, 0.15),                   # touched, never carried near the receptacle
          ep(False, -0.001, 0.15),                  # penetrating contact counts as contact
          ep(False, 0.0, 0.02)]                     # carried within 5 cm, not placed
    assert [R.failure_mode(r) for r in rs[1:]] == ["no contact", "not carried", "not carried", "not placed"]
    f = R.failure_modes(rs)
    assert (f["no contact"], f["not carried"], f["not placed"]) == (25.0, 50.0, 25.0)
    assert f["median_object_receptacle_cm"] == pytest.approx(15.0)
    assert R.failure_modes([ep(True, 0.0, 0.0)]) is None
    # A missing measurement is the most conservative mode, never a crash.
    assert R.failure_mode({"success": False, "min_finger_object_m": None}) == "no contact"
    assert R.failure_mode({"success": False, "min_finger_object_m": 0.0,
                           "min_object_receptacle_m": float("nan")}) == "not carried"


def test_report_paths_are_relative_not_the_machine_s(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "configs").mkdir()
    assert R.portable_path(str(tmp_path / "configs" / "a.toml")) == "configs/a.toml"
    assert R.portable_path("/elsewhere/checkout/configs/libero-object-ar.toml") == "configs/libero-object-ar.toml"
    assert R.portable_path("/no/config/dir/x.toml") == "/no/config/dir/x.toml"
    assert R.portable_path(None) == "–"


def test_matched_success_statistics():
    from wasd_eval import matched as M
    lo, hi = M.wilson(64, 100)
    assert abs(lo - 0.542) < 1e-3 and abs(hi - 0.727) < 1e-3
    assert M.binom_tail(0, 5) == 1.0 and M.binom_tail(5, 5) == 1 / 32
    assert abs(M.mcnemar_two_sided(12, 1) - 0.00342) < 1e-4  # 2 * P(X >= 12 | 13, 1/2)
    assert M.matches(100, 62, 64, 5, 3)[0]  # 2 points down, 5 vs 3 discordant
    assert not M.matches(100, 58, 64, 8, 2)[0]  # 6 points down: outside the margin
    ok, p = M.matches(100, 61, 64, 6, 0)  # 3 points down but 6 / 0 discordant: worse
    assert not ok and p < 0.05


def test_matched_success_picks_the_fastest_matching_config_per_family(tmp_path):
    recs = []
    for ep in range(20):
        ar = fake("ar", ep < 10, 0.5, 20.0, 0, 60, ep)
        ar["world_bias"] = "none"
        fast = fake("fast", ep < 9, 0.5, 10.0, 50, 10, ep)  # 5 points down, 1 / 0 discordant: matches
        fast["world_bias"] = "none"
        faster = fake("faster", ep < 4, 0.5, 5.0, 50, 10, ep)  # 6 episodes lost: worse
        faster["world_bias"] = "none"
        wa = fake("wa", ep < 11, 0.5, 16.0, 50, 10, ep)  # WA family, better than AR
        recs += [ar, fast, faster, wa]
    from wasd_eval import matched as M
    d = R.Data(recs)
    pts = {(r["suite"], r["family"]): r for r in M.operating_points(d)}
    assert pts[("libero_spatial", "plain")]["config"] == "fast"
    assert pts[("libero_spatial", "plain")]["speedup"] == 2.0
    assert pts[("libero_spatial", "WA")]["config"] == "wa"
    jl = tmp_path / "r.jsonl"
    jl.write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = tmp_path / "report.md"
    R.main([str(jl), "--out", str(out)])
    md = out.read_text()
    assert "## Matched-success speedup" in md and "WA / plain operating-point speed: libero_spatial: 0.62" in md


def test_paired_table_counts_discordant_episodes_against_the_baseline(tmp_path):
    """Only-baseline / only-config solved counts and the exact two-sided McNemar p, per config."""
    recs = []
    for ep in range(12):
        recs.append(fake("ar", ep < 6, 0.5, 20.0, 0, 60, ep))
        recs.append(fake("lossy", ep in (0, 1, 2, 6), 0.5, 10.0, 50, 10, ep))  # 3 lost, 1 gained
    from wasd_eval import matched as M
    rows = M.paired_rows(R.Data(recs))
    assert [(r["config"], r["reference"], r["n"], r["k"], r["k_ref"], r["b"], r["c"]) for r in rows] == [
        ("lossy", "ar", 12, 4, 6, 3, 1)]
    assert rows[0]["p"] == pytest.approx(0.625)  # 2 * P(X >= 3), X ~ Bin(4, 1/2)
    jl = tmp_path / "r.jsonl"
    jl.write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = tmp_path / "report.md"
    R.main([str(jl), "--out", str(out)])
    assert "| 12 | 4 (6) | 3 / 1 | 0.625 |" in out.read_text()


def test_a_drafterless_config_with_prefill_drafting_is_not_ar():
    """Prefill drafting without a drafter model is not the AR baseline (records written before the
    `autoregressive` field knew it say so in their drafter table)."""
    r = fake("pd", True, 0.5, 10.0, 0, 30, 0)
    r["autoregressive"], r["drafter"] = True, {"kind": "none", "prefill_draft": "previous-action"}
    assert not R.is_ar(r) and not R.exact_ar(r)
    r["drafter"] = {"kind": "none"}
    assert R.is_ar(r)


def test_config_info_of_prefill_drafting_configs():
    exact = load_config(ROOT / "configs" / "libero-object-ar-prefill-draft.toml")
    loose = load_config(ROOT / "configs" / "libero-object-ar-prefill-draft-rho10.toml")
    assert not exact.autoregressive and exact.rho == 0.0
    assert not loose.autoregressive and loose.rho == 10.0
    assert exact.as_record()["drafter"]["prefill_draft"] == "previous-action"

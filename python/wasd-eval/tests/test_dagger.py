"""DAgger rollouts (``wasd_eval.dagger``) with the tiny fixture model on LIBERO (needs wasd-sim and
the `wasd` module)."""
from pathlib import Path

import numpy as np
import pytest

wasd = pytest.importorskip("wasd")
h5py = pytest.importorskip("h5py")
pytest.importorskip("wasd_sim.env")

from wasd_eval import dagger as D  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
SUITE, TASK, STEPS = "libero_spatial", 0, 8
TASK_NAME = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"


def run(out, init_states, beta=0.5):
    D.main(["--config", str(ROOT / "configs" / "tiny-ar.toml"), "--suite", SUITE, "--task", str(TASK),
            "--init-states", init_states, "--out", str(out), "--max-steps", str(STEPS), "--beta", str(beta)])
    return D.dagger_file(out, SUITE, TASK_NAME)


def demos(path):
    with h5py.File(path, "r") as f:
        d = f["data"]
        assert d.attrs["source"] == "wasd_eval.dagger" and d.attrs["suite"] == SUITE
        return {int(d[k].attrs["init_state_idx"]): {
            "actions": d[k]["actions"][()], "labels": d[k]["expert_actions"][()],
            "frames": d[k]["obs/agentview_rgb"].shape, "states": len(d[k]["states"]),
            "geometry": len(d[k]["geometry/finger_object"]), "expert_steps": int(d[k].attrs["expert_steps"]),
            "complete": bool(d[k].attrs["complete"]), "phases": [x.decode() for x in d[k]["expert_phase"][()]]} for k in d if k.startswith("demo_")}


def test_rollouts_label_every_step_resume_and_repeat(tmp_path):
    """Every executed step is stored with the expert's label for the state before it; with beta
    0.5 the executed action is the label on the steps the coin gave to the expert; a rerun skips
    the init states already in the file and redoes an interrupted one; the same seed gives the same
    file contents."""
    path = run(tmp_path / "a", "0,1")
    got = demos(path)
    assert sorted(got) == [0, 1]
    for ep in got.values():
        assert ep["complete"] and ep["actions"].shape == ep["labels"].shape == (STEPS, 7)
        assert ep["frames"] == (STEPS, 128, 128, 3) and ep["states"] == ep["geometry"] == STEPS
        assert len(ep["phases"]) == STEPS and ep["phases"][0] == "above"
        same = np.all(ep["actions"] == ep["labels"], axis=1)
        assert same.sum() >= ep["expert_steps"]  # the policy may agree by chance, never less
        assert np.all(np.abs(ep["labels"][:, 6]) == 1.0) and np.all(np.abs(ep["labels"]) <= 1.0)
    assert sum(e["expert_steps"] for e in got.values()) > 0
    assert not all(np.array_equal(e["actions"], e["labels"]) for e in got.values())  # the policy drove
    with h5py.File(path, "a") as f:  # an interrupted write: no "complete" attribute
        f["data"].create_group("demo_9").attrs["init_state_idx"] = 2
    run(tmp_path / "a", "0-2")
    with h5py.File(path, "r") as f:
        assert "demo_9" not in f["data"] and sorted(k for k in f["data"] if k.startswith("demo_")) == \
            ["demo_0", "demo_1", "demo_2"]
    again = demos(path)
    assert sorted(again) == [0, 1, 2]
    for k in (0, 1):
        assert np.array_equal(again[k]["actions"], got[k]["actions"])
    # the same seed, again, through --tasks (a child process per task): the same file contents
    D.main(["--config", str(ROOT / "configs" / "tiny-ar.toml"), "--suite", SUITE, "--tasks", str(TASK),
            "--procs", "1", "--init-states", "1", "--out", str(tmp_path / "b"), "--max-steps", str(STEPS),
            "--beta", "0.5"])
    assert (tmp_path / "b" / f"task{TASK}.log").exists()
    other = demos(D.dagger_file(tmp_path / "b", SUITE, TASK_NAME))
    assert np.array_equal(other[1]["actions"], got[1]["actions"])
    assert np.array_equal(other[1]["labels"], got[1]["labels"])


def test_beta_out_of_range_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="beta"):
        run(tmp_path, "0", beta=1.5)


def test_unknown_expert_variant_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(SystemExit, match="expert-variant"):
        D.main(["--config", str(ROOT / "configs" / "tiny-ar.toml"), "--suite", SUITE, "--task", str(TASK),
                "--init-states", "0", "--out", str(tmp_path), "--expert-variant", "nope"])
    assert not any(tmp_path.iterdir())


def test_tasks_names_each_failed_task_and_its_log(tmp_path):
    """--tasks: a child that fails (here: no such config) is reported with its task id and log."""
    with pytest.raises(SystemExit, match=r"task\(s\) 0 \(log: .*task0.log\), 1 \(log: .*task1.log\)"):
        D.main(["--config", str(tmp_path / "missing.toml"), "--suite", SUITE, "--tasks", "0,1", "--procs", "2",
                "--init-states", "0", "--out", str(tmp_path)])
    assert "missing.toml" in (tmp_path / "task0.log").read_text()


def test_task_and_tasks_are_exclusive_and_tasks_must_parse(tmp_path):
    cfg = str(ROOT / "configs" / "tiny-ar.toml")
    with pytest.raises(SystemExit):
        D.main(["--config", cfg, "--task", "0", "--tasks", "0-1", "--init-states", "0", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="--tasks"):
        D.main(["--config", cfg, "--tasks", "zero", "--init-states", "0", "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_each_tasks_child_gets_the_parsed_options_as_one_task_command():
    """The child command is built from the parsed namespace: abbreviated and ``--opt=v`` options
    reach every child as argparse read them, and the child parses back to the parent's options
    with ``--task t`` in place of ``--tasks``/``--procs``."""
    a = D.parser().parse_args(["--config", "c.toml", "--tasks", "0-2", "--proc", "2", "--init", "3-4", "--out", "o",
                               "--max-step", "5", "--beta=0.25", "--seed", "7"])
    for t in D.parse_ids(a.tasks):
        c = D.parser().parse_args(D.child_argv(a, t))
        assert (c.task, c.tasks, c.procs) == (t, None, 1)
        assert {k: v for k, v in vars(c).items() if k not in ("task", "tasks", "procs")} == \
            {k: v for k, v in vars(a).items() if k not in ("task", "tasks", "procs")}
    assert "--max-steps" not in D.child_argv(D.parser().parse_args(["--config", "c", "--tasks", "0", "--init-states",
                                                                    "0", "--out", "o"]), 0)

"""Open-loop replay (``wasd_eval.replay``) with the tiny fixture model on a demo file written here."""
import json
from pathlib import Path

import numpy as np
import pytest

from wasd_eval import replay as R

ROOT = Path(__file__).resolve().parents[3]


def test_pick_demos_keeps_the_held_out_last_one():
    names = [f"demo_{i}" for i in (0, 10, 2, 1)]
    assert R.pick_demos(names, 2) == ["demo_0", "demo_10"]
    assert R.pick_demos(names, 1) == ["demo_10"]
    assert R.pick_demos(names, 0) == ["demo_0", "demo_1", "demo_2", "demo_10"]


def test_compare_measures_per_dimension_and_gripper():
    want = np.zeros((10, 7))
    want[:, 6] = -1
    pred = want.copy()
    pred[:, 2] = 0.5
    pred[5:, 6] = 1
    c = R.compare(pred, want)
    assert c["mean_abs_err"]["z"] == 0.5 and c["mean_abs_err"]["x"] == 0.0
    assert c["xyz_mean_abs_err"] == pytest.approx(0.5 / 3) and c["gripper_agreement"] == 0.5
    assert c["xyz_err_by_tenth"] == pytest.approx([0.5 / 3] * 10)


def test_replay_against_the_policys_own_actions(tmp_path):
    """Labels = the actions the same policy gives on those frames (a second, independent loop):
    zero error and full gripper agreement; shifting z by 0.25 in the labels reads back as 0.25."""
    wasd = pytest.importorskip("wasd")
    h5py = pytest.importorskip("h5py")
    cfg = ROOT / "configs" / "tiny-ar.toml"
    policy = wasd.Policy.from_config(str(cfg))
    rng = np.random.default_rng(0)
    instr = "pick up the black bowl and place it on the plate"
    path = tmp_path / "task_demo.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update({"instruction": instr, "image_rotated_180": True})
        for k in range(2):
            frames = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8)
            own = []
            policy.reset()
            for t, img in enumerate(frames):
                a, _ = policy.act(img, instr, step=t)
                own.append(R.libero_action(a))
            own = np.asarray(own)
            if k == 1:
                own[:, 2] += 0.25
            g = data.create_group(f"demo_{k}")
            g.create_group("obs").create_dataset("agentview_rgb", data=frames)
            g.create_dataset("expert_actions", data=own.astype(np.float32))
    out = R.main(["--config", str(cfg), "--demos", str(tmp_path), "--per-file", "0", "--out", str(tmp_path / "r.json")])
    d0, d1 = out["per_demo"]
    assert d0["xyz_mean_abs_err"] < 1e-6 and d0["gripper_agreement"] == 1.0
    assert d1["mean_abs_err"]["z"] == pytest.approx(0.25, abs=1e-6) and d1["mean_abs_err"]["x"] < 1e-6
    assert json.loads((tmp_path / "r.json").read_text())["config"]["model_hashes"]["target"]

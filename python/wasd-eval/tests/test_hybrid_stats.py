"""HeiSD's hybrid boundary statistics (``wasd_eval.hybrid_stats`` over ``wasd.fused_metric_statistics``):
the integration of actions, the statistics of known geometry, and the TOML table as a config."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from wasd_eval import hybrid_stats as H

ROOT = Path(__file__).resolve().parents[3]


def test_integrated_xyz_is_the_running_sum_of_the_first_three_values():
    a = np.array([[1, 0, 0, 9, 9, 9, -1], [0, 2, 0, 9, 9, 9, 1], [0, 0, 3, 9, 9, 9, 1]], np.float32)
    assert H.integrated_xyz(a) == [[1, 0, 0], [1, 2, 0], [1, 2, 3]]
    with pytest.raises(ValueError):
        H.integrated_xyz(np.zeros((4, 2)))


def circle_actions(r: float, step: float, n: int) -> np.ndarray:
    """Actions whose running sum walks a circle of radius ``r`` by ``step`` radians."""
    pts = np.array([[r * math.cos(step * i), r * math.sin(step * i), 0.0] for i in range(n + 1)])
    a = np.zeros((n, 7))
    a[:, :3] = np.diff(pts, axis=0)
    return a


def write_demos(path: Path, demos):
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update({"instruction": "walk in circles", "image_rotated_180": True})
        for k, a in enumerate(demos):
            g = data.create_group(f"demo_{k}")
            g.create_dataset("expert_actions", data=a)
            g.create_dataset("actions", data=np.full_like(a, 0.5))  # must not be used


def test_statistics_of_known_geometry_and_the_table_as_a_config(tmp_path):
    wasd = pytest.importorskip("wasd")
    tight, wide = circle_actions(0.02, 0.1, 40), circle_actions(0.2, 0.05, 40)
    line = np.zeros((20, 7))
    line[:, 0] = 0.02
    write_demos(tmp_path / "task_demo.hdf5", [tight, wide, line])
    out = tmp_path / "stats.json"
    assert H.main(["--demos", str(tmp_path), "--out", str(out)]) == 0
    st = json.loads(out.read_text())
    assert st["format"] == H.FORMAT and st["demos"] == 3 and st["points"] == 100
    assert st["windows"] == 26 + 26 + 6 and st["collinear"] == 6 and st["stationary"] == 0
    assert st["radius"]["min"] == pytest.approx(0.02) and st["radius"]["p95"] == pytest.approx(0.2)
    # rank ceil(0.95 * 58) = 56: the line's 14 x 0.02
    assert st["path"]["p95"] == pytest.approx(0.28)
    share = [r["share"] for r in st["retrieval_share"]]
    assert share == sorted(share, reverse=True) and 0 < share[-1] and share[0] < 1
    # tau 0.5: the tight circle (26 windows) goes to the drafter, the rest to retrieval
    assert dict((r["tau"], r["share"]) for r in st["retrieval_share"])[0.5] == pytest.approx(32 / 58)
    # The table is a valid config section: a hybrid HeiSD policy builds with it and acts.
    overrides = ('[drafter]\nkind = "hybrid"\ndir = "../fixtures/tiny/drafter"\nshape = "tree"\n'
                 "total_tokens = 10\ndepth = 3\ntop_k = 3\n" + st["toml"])
    p = wasd.Policy.from_config(str(ROOT / "configs" / "tiny-heisd.toml"), overrides=overrides)
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    for t in range(3):
        action, stats = p.act(img, "pick up the alphabet soup and place it in the basket", step=t)
        assert action.shape == (7,) and stats["modes"][0] in ("Drafter", "Retrieval", "Skipped")


def test_binding_refuses_bad_input():
    wasd = pytest.importorskip("wasd")
    with pytest.raises(ValueError, match="window"):
        wasd.fused_metric_statistics([[[0, 0, 0]] * 20], window=1)
    with pytest.raises(ValueError, match="alpha"):
        wasd.fused_metric_statistics([[[0, 0, 0]] * 20], alpha=1.5)
    with pytest.raises(ValueError, match="non-finite"):
        wasd.fused_metric_statistics([[[0, 0, float("nan")]] * 20])
    with pytest.raises((TypeError, ValueError)):
        wasd.fused_metric_statistics([[[0, 0]] * 20])
    empty = wasd.fused_metric_statistics([[[0, 0, 0]] * 3], taus=[0.5])
    assert empty["windows"] == 0 and empty["radius"] is None and empty["retrieval_share"] == [(0.5, 0.0)]

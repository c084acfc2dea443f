"""The HDF5 → .wret retrieval-store converter (no torch needed)."""
import struct
from pathlib import Path

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")
pytest.importorskip("onnxruntime")

from wasd_train.retrieval_store import OpenVlaCodec, build, env_to_dataset_gripper, read_header

ROOT = Path(__file__).resolve().parents[3]
TINY = ROOT / "fixtures" / "tiny"


def write_demo(path: Path, steps: int = 5) -> np.ndarray:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, size=(steps, 7)).astype(np.float32)
    actions[:, 6] = np.where(np.arange(steps) < 3, -1.0, 1.0)
    with h5py.File(path, "w") as h:
        g = h.create_group("data").create_group("demo_0")
        g.create_dataset("actions", data=actions)
        g.create_group("obs").create_dataset(
            "agentview_rgb", data=rng.integers(0, 255, size=(steps, 96, 96, 3), dtype=np.uint8))
    return actions


def test_store_layout_and_tokens(tmp_path):
    actions = write_demo(tmp_path / "d.hdf5")
    out = tmp_path / "s.wret"
    info = build(TINY, [tmp_path / "d.hdf5"], out, None, lookahead=2, world_bias=True)
    assert info["entries"] == 5 and info["key_dim"] == 64 and info["lookahead"] == 2
    assert read_header(out) == {k: info[k] for k in read_header(out)}
    raw = out.read_bytes()
    entry = 64 * 4 + 7 * 3 * 4
    assert len(raw) == 36 + 5 * entry
    import json
    m = json.loads((TINY / "manifest.json").read_text())
    s = m["action"]["norm_stats"]["libero_object"]
    codec = OpenVlaCodec(512, 256, s["q01"], s["q99"], s["mask"])
    want = codec.encode(env_to_dataset_gripper(actions)[4])
    last = raw[36 + 4 * entry + 64 * 4:36 + 5 * entry]
    toks = struct.unpack("<21I", last)
    assert list(toks[:7]) == list(want)  # current action
    assert list(toks[7:14]) == list(want)  # look-ahead clamped at the end of the demo
    # Gripper: -1 (open) in the env -> 1.0 in the dataset -> the top action token bin.
    assert env_to_dataset_gripper(actions)[0, 6] == 1.0


def test_codec_matches_the_rust_golden_values():
    c = OpenVlaCodec(32000, 256, [0] * 7, [1] * 7, [False] * 7)
    assert list(c.encode([-1, -0.5, 0, 0.004, 0.5, 0.99, 1.0])) == [31999, 31936, 31872, 31871, 31808, 31746, 31744]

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


def write_demo(path: Path, steps: int = 5, instruction: str | None = None, demos: int = 1) -> np.ndarray:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, size=(steps, 7)).astype(np.float32)
    actions[:, 6] = np.where(np.arange(steps) < 3, -1.0, 1.0)
    with h5py.File(path, "w") as h:
        data = h.create_group("data")
        if instruction is not None:
            data.attrs["instruction"] = instruction
        for d in range(1, demos):
            g = data.create_group(f"demo_{d}")
            g.create_dataset("actions", data=actions)
            g.create_group("obs").create_dataset(
                "agentview_rgb", data=rng.integers(0, 255, size=(steps, 96, 96, 3), dtype=np.uint8))
        g = data.create_group("demo_0")
        g.create_dataset("actions", data=actions)
        g.create_group("obs").create_dataset(
            "agentview_rgb", data=rng.integers(0, 255, size=(steps, 96, 96, 3), dtype=np.uint8))
    return actions


def test_store_layout_and_tokens(tmp_path):
    actions = write_demo(tmp_path / "d.hdf5")
    out = tmp_path / "s.wret"
    info = build(TINY, [tmp_path / "d.hdf5"], out, None, lookahead=2, world_bias=True, collections="none")
    assert info["version"] == 1 and "collections" not in info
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


def test_task_collections_layout(tmp_path):
    """--collections task (the default): version 2, one collection per task named by the file's
    instruction (else its LIBERO file name), files of one task merged, each entry tagged with its
    task; the keys and tokens are the version-1 store's, entry for entry."""
    write_demo(tmp_path / "a.hdf5", steps=4, instruction="Open the drawer", demos=2)
    write_demo(tmp_path / "close_the_drawer_demo.hdf5", steps=3)
    write_demo(tmp_path / "c.hdf5", steps=2, instruction=" open the drawer ")  # same task as a.hdf5
    files = [tmp_path / "a.hdf5", tmp_path / "close_the_drawer_demo.hdf5", tmp_path / "c.hdf5"]
    v2, v1 = tmp_path / "v2.wret", tmp_path / "v1.wret"
    info = build(TINY, files, v2, None, lookahead=1, world_bias=True)
    build(TINY, files, v1, None, lookahead=1, world_bias=True, collections="none")
    assert info["version"] == 2 and info["collections"] == ["Open the drawer", "close the drawer"]
    assert info["entries"] == 4 * 2 + 3 + 2
    raw, old = v2.read_bytes(), v1.read_bytes()
    names = 4 + (4 + 15) + (4 + 16)
    entry = (64 + 7 * 2) * 4
    assert len(raw) == 36 + names + info["entries"] * (4 + entry)
    assert raw[8:12] == struct.pack("<I", 2) and raw[12:36] == old[12:36]
    ids = []
    for i in range(info["entries"]):
        at = 36 + names + i * (4 + entry)
        ids.append(struct.unpack("<I", raw[at:at + 4])[0])
        assert raw[at + 4:at + 4 + entry] == old[36 + i * entry:36 + (i + 1) * entry]
    assert ids == [0] * 8 + [1] * 3 + [0] * 2
    with pytest.raises(ValueError):
        build(TINY, files, v2, None, collections="tasks")


def test_codec_matches_the_rust_golden_values():
    c = OpenVlaCodec(32000, 256, [0] * 7, [1] * 7, [False] * 7)
    assert list(c.encode([-1, -0.5, 0, 0.004, 0.5, 0.99, 1.0])) == [31999, 31936, 31872, 31871, 31808, 31746, 31744]


def test_a_proprio_target_keys_each_frame_with_its_robot_state(tmp_path):
    """fixtures/tiny-proprio: the keys come from the vision pass fed the demo's obs/gripper_states
    (as the Rust policy feeds the state at run time); a demo without the state is refused."""
    import json

    import onnxruntime as ort

    from wasd_train.retrieval_store import pixel_values

    proprio_dir = TINY.parent / "tiny-proprio"
    write_demo(tmp_path / "d.hdf5")
    with pytest.raises(ValueError, match="demo_0 has no obs/gripper_states"):
        build(proprio_dir, [tmp_path / "d.hdf5"], tmp_path / "none.wret", None, collections="none")
    states = np.array([[0.039, -0.039], [0.03, -0.03], [0.02, -0.02], [0.01, -0.01], [0.0, 0.0]], np.float32)
    with h5py.File(tmp_path / "d.hdf5", "a") as h:
        h["data/demo_0/obs"].create_dataset("gripper_states", data=states)
        frames = h["data/demo_0/obs/agentview_rgb"][()]
    out = tmp_path / "s.wret"
    info = build(proprio_dir, [tmp_path / "d.hdf5"], out, None, lookahead=0, collections="none")
    assert info["entries"] == 5 and info["key_dim"] == 64
    spec = json.loads((proprio_dir / "manifest.json").read_text())["image"]
    vision = ort.InferenceSession(str(proprio_dir / "vision_encoder.onnx"))
    raw = out.read_bytes()
    entry = 64 * 4 + 7 * 4
    for t in (0, 4):
        key = np.frombuffer(raw[36 + t * entry: 36 + t * entry + 64 * 4], "<f4")
        want = vision.run(None, {"pixel_values": pixel_values(frames[t], spec), "proprio": states[t][None]})[0][0].mean(0)
        assert np.allclose(key, want, atol=1e-5), t
        other = vision.run(None, {"pixel_values": pixel_values(frames[t], spec), "proprio": states[4 - t][None]})[0][0].mean(0)
        assert not np.allclose(key, other, atol=1e-3), t  # the state matters to the key

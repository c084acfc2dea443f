"""Shared pieces of the training-pipeline tests: tiny HDF5 demos in ``wasd_sim.collect``'s layout,
the whole pipeline at tiny dims, and checks of its exports."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("peft")
pytest.importorskip("onnx")
h5py = pytest.importorskip("h5py")
ort = pytest.importorskip("onnxruntime")

from wasd_train import pipeline as pl  # noqa: E402

TASKS = ["pick up the alphabet soup and place it in the basket", "pick up the ketchup and place it in the basket"]
TARGETS = ["ar_target", "wa_target", "wa_novideo_target"]
DRAFTERS = {"drafter_ar": "ar_target", "drafter_wa": "wa_target"}
DT = {"tensor(float)": "float32", "tensor(int64)": "int64"}
SMOKE_SIZE = ["--image", "32", "--hidden", "32", "--layers", "2", "--heads", "4", "--kv-heads", "2",
              "--intermediate", "64", "--vision-width", "32", "--wab-width", "16", "--token-merge", "2"]


def write_demo_file(path, instruction, n_demos, t, size, rng, expert_labels=False, gripper_states=False):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update({"suite": "libero_object", "instruction": instruction, "language": instruction,
                           "image_rotated_180": True})
        for k in range(n_demos):
            g = data.create_group(f"demo_{k}")
            a = rng.uniform(-1, 1, size=(t, 7)).astype(np.float32)
            a[:, 3:6] *= 0.05
            a[:, 6] = np.where(np.arange(t) < t // 2, -1.0, 1.0)  # env convention: -1 open, +1 close
            g.create_dataset("actions", data=a)
            if expert_labels:  # wasd_sim.collect with --noise: the noise-free labels beside them
                g.create_dataset("expert_actions", data=np.clip(a * 0.5, -1, 1))
            frames = rng.integers(0, 256, size=(t + 1, size, size, 3), dtype=np.uint8)
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=frames[:t])
            if gripper_states:  # wasd_sim.collect's obs/gripper_states: the finger qpos, open then closing
                q = np.where(np.arange(t)[:, None] < t // 2, 0.039, 0.01) * np.array([1.0, -1.0])
                obs.create_dataset("gripper_states", data=(q + rng.normal(0, 1e-3, size=(t, 2))).astype(np.float32))
            g.create_group("final_obs").create_dataset("agentview_rgb", data=frames[t:])
            g.attrs["complete"] = True


def tiny_pipeline(root, *extra, steps=3):
    """The whole pipeline on two tiny demo files (2 demos of 6 frames each) with tiny dims: ROOT/models."""
    rng = np.random.default_rng(0)
    demos = root / "demos"
    demos.mkdir()
    for i, ins in enumerate(TASKS):
        write_demo_file(demos / f"task{i}_demo.hdf5", ins, n_demos=2, t=6, size=64, rng=rng, expert_labels=i == 0)
    out = root / "models"
    pl.main(["--demos", str(demos), "--out", str(out), "--budget-minutes", "1", "--max-steps", str(steps), "--seed", "0",
             "--threads", "1", "--image", "32", "--hidden", "32", "--layers", "2", "--heads", "4", "--kv-heads", "2",
             "--intermediate", "64", "--vision-width", "32", "--wab-width", "16", "--lora-r", "2",
             "--batch", "4", "--batch-vae", "4", "--batch-drafter", "4", "--token-merge", "2", *extra])
    return out


def finite_losses(history):
    assert history, "no logged steps"
    for row in history:
        for k, v in row.items():
            if k not in ("step", "t", "lr") and isinstance(v, float):
                assert math.isfinite(v), (k, row)


def check_against_manifest(path, spec):
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for got, want in ((s.get_inputs(), spec["inputs"]), (s.get_outputs(), spec["outputs"])):
        assert [g.name for g in got] == [w["name"] for w in want], path
        for g, w in zip(got, want):
            assert DT[g.type] == w["dtype"], (path, g.name)
            assert len(g.shape) == len(w["shape"]), (path, g.name)
            for a, b in zip(g.shape, w["shape"]):
                assert (isinstance(a, str) and isinstance(b, str)) or a == b, (path, g.name, g.shape, w["shape"])


def tiny_model_and_frames(seed=0):
    from types import SimpleNamespace as NS

    from wasd_train.models import TinyVLA
    from wasd_train.tiny_tokenizer import build_tokenizer

    rng = np.random.default_rng(seed)
    a = NS(hidden=32, layers=2, heads=4, kv_heads=2, intermediate=64, image=32, vision_width=32, vae_channels=4, wab_width=16)
    d = pl.make_dims(a)
    eps = [{"file": "f.hdf5", "demo": f"demo_{k}", "instruction": TASKS[k % 2], "suite": "libero_object",
            "frames": rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8), "next": np.zeros((5, 32, 32, 3), np.uint8),
            "actions": np.concatenate([rng.uniform(-1, 1, (5, 6)), rng.choice([-1.0, 1.0], (5, 1))], 1)}
           for k in range(2)]
    st = pl.norm_stats_from(pl.to_dataset_actions(np.concatenate([e["actions"] for e in eps])))
    torch.manual_seed(seed)
    model = TinyVLA(d).eval()
    return model, pl.Frames(eps, [0, 1], build_tokenizer(), st)


def one_task_demos(root, seed):
    """``root``/demos with one task file of two 6-step demos."""
    demos = root / "demos"
    demos.mkdir()
    write_demo_file(demos / "task0_demo.hdf5", TASKS[0], n_demos=2, t=6, size=64, rng=np.random.default_rng(seed))
    return demos


def initializers(path):
    import onnx
    from onnx import numpy_helper

    return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}


def two_task_demos(tmp_path, seed):
    """Two demo files (both TASKS, 2 demos of 6 steps each) under tmp_path/demos."""
    rng = np.random.default_rng(seed)
    demos = tmp_path / "demos"
    demos.mkdir()
    for i, ins in enumerate(TASKS):
        write_demo_file(demos / f"task{i}_demo.hdf5", ins, n_demos=2, t=6, size=64, rng=rng)
    return demos

"""Open-loop replay: a policy's actions on the frames of recorded demonstrations, against the labels.

    python -m wasd_eval.replay --config configs/libero-spatial-ar.toml \
        --demos data/libero/libero_spatial --per-file 2 --out data/eval/replay.json [--plot replay.png]

Every frame of each chosen demo goes through the Rust policy exactly as in closed loop (the stored
rotated agentview frame, the file's instruction, ``policy.reset()`` at the start of each demo and
``step=t``), and the action (LIBERO post-processing on the gripper) is compared with the demo's
``expert_actions`` (the noise-free expert in the visited state; ``actions`` where absent).

What it tells you that the training log cannot: the training pipeline's held-out numbers are
computed in PyTorch on token ids; this runs the exported ONNX models through the deploy path
(image resize, tokenizer, greedy decoding, un-normalization), so a mismatch anywhere between
training and deployment shows up here as error on the *training* demos. Per demo and overall:
mean |error| per action dimension in env units, the gripper open/close agreement, and the mean
|error| per tenth of the episode (where in the task the policy departs from its data).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .configs import load_config
from .run import libero_action, proprio_kwargs

DIMS = ("x", "y", "z", "roll", "pitch", "yaw")


def demo_files(paths) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        out += sorted(p.rglob("*.hdf5")) if p.is_dir() else [p]
    if not out:
        raise FileNotFoundError(f"no .hdf5 demonstration files under {list(map(str, paths))}")
    return out


def demo_names_and_instruction(data, path) -> tuple[list[str], str]:
    """A ``wasd_sim.collect`` file's ``data`` group: its demo names in index order and its
    instruction; refuses files whose frames are not rotated as the policy sees them."""
    if not bool(data.attrs.get("image_rotated_180", False)):
        raise ValueError(f"{path}: frames are not rotated by 180 degrees (not a wasd_sim.collect file)")
    names = sorted((n for n in data.keys() if n.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
    return names, str(data.attrs.get("instruction", data.attrs.get("language", "")))


def pick_demos(names, per_file: int) -> list[str]:
    """The first ``per_file - 1`` demos and the last one (the training pipeline holds out the last)."""
    names = sorted(names, key=lambda k: int(k.split("_")[1]))
    if per_file <= 0 or per_file >= len(names):
        return names
    return names[: per_file - 1] + [names[-1]]


def compare(pred: np.ndarray, want: np.ndarray, bins: int = 10) -> dict:
    """``pred``/``want``: [T, 7] env actions (gripper in {-1, +1})."""
    err = np.abs(pred[:, :6] - want[:, :6])
    t = len(pred)
    tenths = [float(err[int(i * t / bins): max(int((i + 1) * t / bins), int(i * t / bins) + 1), :3].mean())
              for i in range(bins)] if t else []
    return {"steps": int(t), "mean_abs_err": {k: float(v) for k, v in zip(DIMS, err.mean(0))},
            "xyz_mean_abs_err": float(err[:, :3].mean()),
            "gripper_agreement": float(np.mean(np.sign(pred[:, 6]) == np.sign(want[:, 6]))),
            "xyz_err_by_tenth": tenths}


def replay_demo(policy, frames: np.ndarray, instruction: str, states=None) -> np.ndarray:
    """``states``: the demo's ``obs/gripper_states`` ([T, 2], or a zero-argument callable giving
    them), fed as ``proprio`` when the policy's target takes a robot state, unread otherwise."""
    policy.reset()
    out = []
    rows = None
    for t, img in enumerate(frames):
        kw = {}
        if getattr(policy, "proprio_dim", None):
            if rows is None:
                if states is None:
                    raise ValueError("the policy's target takes proprio, and the demo has no obs/gripper_states")
                rows = np.asarray(states() if callable(states) else states)
            kw = proprio_kwargs(policy, rows[t])
        a, _ = policy.act(np.ascontiguousarray(img), instruction, step=t, **kw)
        out.append(libero_action(a))
    return np.asarray(out)


def plot(path: Path, pred: np.ndarray, want: np.ndarray, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("x", "y", "z", "gripper"))):
        j = 6 if name == "gripper" else i
        ax.plot(want[:, j], label="demo label", color="k")
        ax.plot(pred[:, j], label="policy", color="tab:red", alpha=0.8)
        ax.set_ylabel(name)
        ax.set_ylim(-1.1, 1.1)
    axes[0].legend(loc="upper right")
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="wasd TOML policy config")
    p.add_argument("--demos", nargs="+", required=True, help="HDF5 files or directories (wasd_sim.collect layout)")
    p.add_argument("--per-file", type=int, default=2, help="demos per file: the first N-1 and the last (0 = all)")
    p.add_argument("--out", required=True, help="JSON summary")
    p.add_argument("--plot", default=None, help="PNG of x/y/z/gripper over the first replayed demo")
    args = p.parse_args(argv)

    import h5py
    import wasd

    info = load_config(args.config)
    policy = wasd.Policy.from_config(str(info.path))
    rows, preds, wants = [], [], []
    t0 = time.time()
    for f in demo_files(args.demos):
        with h5py.File(f, "r") as h:
            data = h["data"]
            names, instr = demo_names_and_instruction(data, f)
            for k in pick_demos(names, args.per_file):
                g = data[k]
                key = "expert_actions" if "expert_actions" in g else "actions"
                want = g[key][()].astype(np.float64)
                pred = replay_demo(policy, g["obs/agentview_rgb"][()], instr,
                                   states=lambda g=g: g["obs/gripper_states"][()])
                r = {"file": f.name, "demo": k, "labels": key, **compare(pred, want)}
                rows.append(r)
                preds.append(pred)
                wants.append(want)
                print(f"{f.name[:48]:48s} {k:8s} T={r['steps']:3d} xyz |err| {r['xyz_mean_abs_err']:.3f} "
                      f"gripper {r['gripper_agreement']:.3f}", flush=True)
                if args.plot and len(rows) == 1:
                    plot(Path(args.plot), pred, want, f"{info.name}: {f.name} {k}")
    overall = compare(np.concatenate(preds), np.concatenate(wants))
    del overall["xyz_err_by_tenth"]
    overall["xyz_err_by_tenth_mean"] = [float(np.mean([r["xyz_err_by_tenth"][i] for r in rows])) for i in range(10)]
    out = {"format": "wasd-replay/1", "command": "python -m wasd_eval.replay " + " ".join(sys.argv[1:] if argv is None else argv),
           "config": info.as_record(), "demos": len(rows), "seconds": round(time.time() - t0, 1),
           "overall": overall, "per_demo": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(overall, indent=1))
    return out


if __name__ == "__main__":
    main()

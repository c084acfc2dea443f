#!/usr/bin/env python3
"""Writes fixtures/observations/libero_object/ (or --out): recorded LIBERO agentview frames (128x128,
rotated 180 degrees as the policy sees them) from the held-out demonstration of each task (the
last demo per file; the training pipeline holds it out), 4 evenly spaced frames per demo, with
the task instruction and step, for `wasd bench` and the README's main job. Each entry also
carries the robot's gripper state at that frame (`proprio`: the two finger joint positions,
`obs/gripper_states`, which the simulator reports as `robot0_gripper_qpos`) when the demos have
it, as float32 values: targets that declare `proprio` in their manifest need it, the others ignore
it (`--no-proprio` leaves it out).

    .venv-sim/bin/python scripts/record_libero_observations.py --frames 3  # the bundled LIBERO-Object set's demos
    .venv-sim/bin/python scripts/record_libero_observations.py --demos data/libero/libero_spatial \
        --out fixtures/observations/libero_spatial --frames 3

The demonstrations come from `python -m wasd_sim.collect --suite libero_object ...`.
"""
import argparse
import json
import os
import struct
import zlib
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def write_png(path, a):
    h, w, _ = a.shape
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))

    def chunk(t, data):
        c = struct.pack(">I", len(data)) + t + data
        return c + struct.pack(">I", zlib.crc32(t + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--demos", type=Path, default=ROOT / "data/libero-press/libero_object")
    p.add_argument("--out", type=Path, default=ROOT / "fixtures/observations/libero_object")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--no-proprio", action="store_true", help="leave the gripper state out of the entries")
    a = p.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    obs = []
    files = sorted(a.demos.glob("*.hdf5"))
    # 20 characters of the task name tell LIBERO-Object's files apart; LIBERO-Spatial's all start
    # "pick_up_the_black_bowl_", so there the task index and what follows the common prefix
    distinct = len({f.stem[:20] for f in files}) == len(files)
    common = len(os.path.commonprefix([f.stem for f in files]))
    for i, f in enumerate(files):
        tag = f.stem[:20] if distinct else f"task{i:02d}_{f.stem[common:][:20]}"
        with h5py.File(f, "r") as h:
            data = h["data"]
            names = sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
            d = data[names[-1]]
            instr = str(d.attrs.get("instruction", f.stem.replace("_demo", "").replace("_", " ")))
            frames = d["obs/agentview_rgb"][()]
            state = None if a.no_proprio or "obs/gripper_states" not in d else d["obs/gripper_states"][()].astype(np.float32)
            for t in np.linspace(0, len(frames) - 1, a.frames).astype(int)[:a.frames]:
                name = f"{tag}_{names[-1]}_{t:03d}.png".replace("_demo_demo", "_demo")
                write_png(a.out / name, frames[t].astype(np.uint8))
                entry = {"image": name, "instruction": instr, "step": int(t)}
                if state is not None:  # float32, written so that it reads back to the same float32
                    entry["proprio"] = [float(v) for v in state[t]]
                obs.append(entry)
    (a.out / "observations.json").write_text(json.dumps(
        {"format": "wasd-observations/1",
         "source": f"held-out demos (last demo per task) of {a.demos.relative_to(ROOT) if a.demos.is_relative_to(ROOT) else a.demos}; "
                   "regenerate with scripts/record_libero_observations.py",
         "observations": obs}, indent=1))
    print(f"{len(obs)} observations -> {a.out}")


if __name__ == "__main__":
    main()

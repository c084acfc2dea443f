"""What the --grip-noise releases did to the fingers, from the demos' HDF5 files (run from the
repository root; run.sh step 1): per release (a run of steps whose executed gripper command opens
while the label closes), the finger aperture (gripper qpos[0] - qpos[1], metres) when it began, its
largest value over the release and the 4 steps after it (the controller lags a step or two), and
how far the fingers had closed by then; then the median and quartiles over every release.

    .venv-sim/bin/python results/object-grip-noise/releases.py data/libero-press-grip/libero_object"""
import glob
import os
import sys

import h5py
import numpy as np


def releases(actions, labels):
    """[(first, last)] index runs where the executed gripper opens and the label closes."""
    mask = (actions[:, 6] < 0) & (labels[:, 6] > 0)
    runs, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if not m and start is not None:
            runs.append((start, i - 1))
            start = None
    if start is not None:
        runs.append((start, len(mask) - 1))
    return runs


def main(demo_dir):
    rows = []  # (aperture at start, reopened by, aperture at the close's start - at the release's start)
    n_demos = n_with = 0
    for path in sorted(glob.glob(os.path.join(demo_dir, "*_demo.hdf5"))):
        with h5py.File(path, "r") as f:
            for k, g in f["data"].items():
                if not k.startswith("demo_"):
                    continue
                n_demos += 1
                a, e = g["actions"][:], g["expert_actions"][:]
                ap = g["obs/gripper_states"][:, 0] - g["obs/gripper_states"][:, 1]
                close0 = int(np.argmax(e[:, 6] > 0))
                runs = releases(a, e)
                n_with += bool(runs)
                for s, t in runs:
                    after = ap[s:min(t + 5, len(ap))]
                    rows.append((ap[s], after.max() - ap[s], ap[close0] - ap[s]))
    if not rows:
        sys.exit(f"{demo_dir}: no releases")
    r = np.array(rows) * 1000  # mm

    def q(x):
        return f"median {np.median(x):.1f} (quartiles {np.percentile(x, 25):.1f} .. {np.percentile(x, 75):.1f})"
    print(f"{demo_dir}: {n_with}/{n_demos} demos with a release, {len(rows)} releases")
    print(f"  aperture when the release began (mm): {q(r[:, 0])}; closed by then since the close began: {q(r[:, 2])}")
    print(f"  reopened by (largest aperture over the release and 4 steps after, minus at its start, mm): {q(r[:, 1])}; "
          f"reopened > 1 mm in {int((r[:, 1] > 1).sum())}/{len(rows)}, > 3 mm in {int((r[:, 1] > 3).sum())}/{len(rows)}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "data/libero-press-grip/libero_object")

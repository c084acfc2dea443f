"""HeiSD's hybrid boundary statistics for a suite, from its demonstrations.

    python -m wasd_eval.hybrid_stats --demos data/libero/libero_spatial \\
        --out models/libero_spatial/hybrid_metric_stats.json

HeiSD's hybrid drafter picks retrieval or the draft model per control step from a fused metric
of the last ``w`` trajectory points (spec ``docs/specs/verifiers.md`` §3(c)): the mean radius ``R`` of the
circle fitted to them and their path length ``D``, each min-max normalized with the suite's
statistics (min and 95th percentile, clipped), ``F = alpha * R' + (1 - alpha) * D'``, retrieval
when ``F >= tau``. This command computes those statistics the way the drafter sees trajectories
inside our policy: ``HybridDrafter`` integrates the Δxyz of every executed action (the first
three values of the decoded, un-normalized action; the policy feeds no end-effector positions),
so each demonstration becomes the cumulative sum of its actions' xyz (``expert_actions`` where
the file has them, as the targets are trained on them; else ``actions``). Windows, circle fit and
percentiles are the Rust ones (``wasd.fused_metric_statistics``), so what is computed here is
what the boundary computes at run time.

The output JSON has the statistics, the share of windows that would select retrieval for a
range of ``tau`` (the spec does not publish one), and the TOML table for the config.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .replay import demo_files, demo_names_and_instruction

FORMAT = "wasd-hybrid-stats/1"
TAUS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def integrated_xyz(actions: np.ndarray) -> list[list[float]]:
    """The positions ``HybridDrafter::observe_action`` records for these actions: the running
    sum of their first three values, one point after each action."""
    a = np.asarray(actions, np.float64)
    if a.ndim != 2 or a.shape[1] < 3:
        raise ValueError(f"actions must be [T, >=3], got shape {a.shape}")
    return np.cumsum(a[:, :3], axis=0).tolist()


def demo_trajectories(paths, first_demo: int = 0, per_file: int = 0) -> tuple[list, list[str]]:
    """Integrated xyz of demos ``first_demo ..`` (``per_file`` of them, 0 = all) of every file."""
    import h5py

    trajs, names = [], []
    for f in demo_files(paths):
        with h5py.File(f, "r") as h:
            data = h["data"]
            demos, _instr = demo_names_and_instruction(data, f)
            demos = demos[first_demo:]
            if per_file > 0:
                demos = demos[:per_file]
            for d in demos:
                g = data[d]
                trajs.append(integrated_xyz(g["expert_actions" if "expert_actions" in g else "actions"][()]))
                names.append(f"{f.name}:{d}")
    return trajs, names


def toml_table(stats: dict, alpha: float, tau: float) -> str:
    r, p = stats["radius"], stats["path"]
    return ("[drafter.hybrid.metric]\n"
            f"window = {stats['window']}\nalpha = {alpha}\ntau = {tau}\n"
            f"radius = {{ min = {r['min']!r}, p95 = {r['p95']!r} }}\n"
            f"path = {{ min = {p['min']!r}, p95 = {p['p95']!r} }}\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", nargs="+", required=True, help="HDF5 files or directories (wasd_sim.collect layout)")
    p.add_argument("--first-demo", type=int, default=0)
    p.add_argument("--per-file", type=int, default=0, help="demos per file from --first-demo (0 = all)")
    p.add_argument("--window", type=int, default=15, help="w (the spec's 15)")
    p.add_argument("--alpha", type=float, default=0.5, help="weight of the radius term (the spec's 0.5)")
    p.add_argument("--tau", type=float, default=0.5, help="the boundary written into the TOML table")
    p.add_argument("--out", required=True, help="JSON summary")
    args = p.parse_args(argv)
    import wasd

    trajs, names = demo_trajectories(args.demos, args.first_demo, args.per_file)
    stats = wasd.fused_metric_statistics(trajs, window=args.window, alpha=args.alpha, taus=list(TAUS))
    if stats["radius"] is None or stats["path"] is None:
        raise SystemExit(f"no full window of {args.window} points in {len(trajs)} demos")
    out = {"format": FORMAT, "command": "python -m wasd_eval.hybrid_stats " + " ".join(sys.argv[1:] if argv is None else argv),
           "demos": len(trajs), "points": int(sum(len(t) for t in trajs)), "points_from": "cumulative sum of the demo actions' xyz",
           "alpha": args.alpha, "tau": args.tau, **stats,
           "retrieval_share": [{"tau": t, "share": s} for t, s in stats["retrieval_share"]],
           "toml": toml_table(stats, args.alpha, args.tau), "demo_names": names}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    share = ", ".join(f"{r['tau']}: {r['share']:.3f}" for r in out["retrieval_share"])
    print(f"{len(trajs)} demos, {stats['windows']} windows ({stats['collinear']} collinear, "
          f"{stats['stationary']} stationary); retrieval share by tau: {share}")
    print(out["toml"], end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""results/seed-spread/summary.txt from run.sh's JSONL files (run from the repository root): F1s1
(F1's recipe, --seed 1) against F1 (seed 0: results/round1-ablation, its episodes on this VM type
from results/more-layouts) and W2 (results/widen-e2: the same recipe at twice the width, seed 0) on
the unseen init states 45-49: tallies, per task, Fisher's exact test (two-sided) and the successes
each pair shares, on the same episodes. Contact: episodes whose minimum finger-to-bowl surface
distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import episodes, per_task, wins  # noqa: E402

RUNS = {
    "F1s1 (F1's recipe, --seed 1, this VM's demos)": [pathlib.Path("results/seed-spread/F1s1-spatial-e2-demos-only-seed1-ema/closed-loop.jsonl")],
    "F1 (seed 0, the Xeon's demos)": [pathlib.Path("results/more-layouts/F1-closed-loop-45-49.jsonl")],
    "W2 (F1's recipe at 2x width, seed 0, this VM's demos)": [pathlib.Path("results/widen-e2/W2-spatial-e2-widened-x2-f1-recipe-ema/closed-loop-45-49.jsonl")],
}
runs = {name: {k: r for k, r in episodes(paths).items() if 45 <= k[1] <= 49} for name, paths in RUNS.items()}
for name, run in runs.items():
    hashes = {r["model_hashes"]["target"][:8] for r in run.values()}
    contact = sum(r["min_finger_object_m"] <= 0 for r in run.values())
    print(f"# {name}: target {', '.join(sorted(hashes)) or '(not run yet)'}")
    print(f"  45-49 {wins(run):3d}/{len(run):<3d}  contact {contact:3d}  per task {per_task(run)}")
print()
print("# Fisher's exact test (two-sided) and shared successes, on the episodes both runs have")
names = list(runs)
for i, a in enumerate(names):
    for b in names[i + 1:]:
        keys = [k for k in runs[a] if k in runs[b]]
        if keys:
            wa = sum(bool(runs[a][k]["success"]) for k in keys)
            wb = sum(bool(runs[b][k]["success"]) for k in keys)
            both = sum(bool(runs[a][k]["success"]) and bool(runs[b][k]["success"]) for k in keys)
            print(f"{a.split()[0]} vs {b.split()[0]}: {wa}/{len(keys)} vs {wb}/{len(keys)}, "
                  f"p = {fisher_p(wa, len(keys), wb, len(keys)):.3f}; succeed in both {both}, "
                  f"{a.split()[0]} only {wa - both}, {b.split()[0]} only {wb - both}")

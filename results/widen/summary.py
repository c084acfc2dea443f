"""results/widen/summary.txt from run.sh's JSONL files (run from the repository root): W1 (F1
widened 2x, trained on G1's demos) on the unseen init states 45-49, against F1, G1 and G2 on the
same episodes on this machine (results/more-layouts): tallies, per task, Fisher's exact test
(two-sided). Contact: episodes whose minimum finger-to-bowl surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from seen_unseen import episodes, paired, tally_line  # noqa: E402

ML = pathlib.Path("results/more-layouts")
RUNS = {
    "W1 (F1 widened 2x to hidden 256, + G1's data)": [pathlib.Path("results/widen/W1-spatial-f1-widened-x2-ema/closed-loop.jsonl")],
    "F1 (hidden 128, 20 demos per task)": [ML / "F1-closed-loop-45-49.jsonl"],
    "G1 (hidden 128, G1's data, 4860 steps)": [ML / "G1-spatial-e2-more-layouts-ema/closed-loop.jsonl"],
    "G2 (hidden 128, G1's data, 8614 steps)": [ML / "G2-spatial-e2-more-layouts-equal-passes-ema/closed-loop.jsonl"],
}
runs = {name: {k: r for k, r in episodes(paths).items() if 45 <= k[1] <= 49} for name, paths in RUNS.items()}
for name, run in runs.items():
    hashes = {r["model_hashes"]["target"][:8] for r in run.values()}
    print(f"# {name}: target {', '.join(sorted(hashes)) or '(not run yet)'}")
    print(tally_line("45-49", run, 5))
print()
print("# Fisher's exact test (two-sided), on the episodes both runs have")
w1 = next(iter(runs))
for other in list(runs)[1:]:
    keys = [k for k in runs[w1] if k in runs[other]]
    if keys:
        wa, wb, _, p = paired(runs[w1], runs[other], keys)
        print(f"W1 vs {other.split()[0]}: {wa}/{len(keys)} vs {wb}/{len(keys)}, p = {p:.3f}")

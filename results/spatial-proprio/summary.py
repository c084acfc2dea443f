"""results/spatial-proprio/summary.txt from run.sh's files (run from the repository root): W1 (P1's
recipe with the gripper-state input, --proprio gripper) against P1 and P1s1 (results/press-demos:
the same recipe, image only, on the same demos) on the unseen init states 45-49 and 25-29:
tallies per group and per task, Fisher's exact test (two-sided) on the episodes both runs have,
and W1 against both image-only seeds pooled."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import F1_RECIPE_GROUPS as GROUPS, compare_runs, demos_lines  # noqa: E402

HERE = pathlib.Path("results/spatial-proprio")
PRESS = pathlib.Path("results/press-demos")
RUNS = {
    "W1 (P1's recipe with the gripper state input)": sorted((HERE / "W1-spatial-e2-press-demos-proprio-ema").glob("closed-loop-*.jsonl")),
    "P1 (image only: results/press-demos)": sorted((PRESS / "P1-spatial-e2-press-demos-ema").glob("closed-loop-*.jsonl")),
    "P1s1 (image only, seed 1)": sorted((PRESS / "P1s1-spatial-e2-press-demos-seed1-ema").glob("closed-loop-*.jsonl")),
}

demos_lines([("press expert (demos.json)", HERE / "demos.json"),
             ("press expert (results/press-demos/demos.json)", PRESS / "demos.json")])
runs = compare_runs({k: v for k, v in RUNS.items() if v}, GROUPS)
w1, p1, p1s1 = list(RUNS)
new = list(runs[w1].values())
old = [r for n in (p1, p1s1) for r in runs[n].values()]
a, b = sum(r["success"] for r in new), sum(r["success"] for r in old)
print()
print(f"with the gripper state: {a}/{len(new)} ({100 * a / len(new):.1f} %) vs image only (P1, P1s1) "
      f"{b}/{len(old)} ({100 * b / len(old):.1f} %), p = {fisher_p(a, len(new), b, len(old)):.3f}")

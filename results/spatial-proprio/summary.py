"""results/spatial-proprio/summary.txt from run.sh's files (run from the repository root): W1 (P1's
recipe with the gripper-state input, --proprio gripper) against P1 and P1s1 (results/press-demos:
the same recipe, image only, on the same demos) on the unseen init states W1 has (45-49; 25-29
where run.sh ran with EPISODE_GROUPS="45-49 25-29"): tallies per group and per task, Fisher's
exact test (two-sided) on the episodes both runs have."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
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
compare_runs({k: v for k, v in RUNS.items() if v}, GROUPS)

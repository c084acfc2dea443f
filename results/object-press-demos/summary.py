"""results/object-press-demos/summary.txt from run.sh's files (run from the repository root): the
demos (expert success per task with the press expert, against the default expert's LIBERO-Object
collection: results/object-e2-recipe/demos.json), then Q1 (O3 continued on the press demos)
against O3 (results/object-e2-recipe: init states 45-49; results/object-more-episodes: 25-29) on
the unseen init states 45-49 and 25-29: tallies per group and per task, Fisher's exact test
(two-sided) on the episodes both runs have, shared successes. Contact: episodes whose minimum
finger-to-object surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from seen_unseen import F1_RECIPE_GROUPS as GROUPS, compare_runs, demos_lines  # noqa: E402

HERE = pathlib.Path("results/object-press-demos")
Q1 = HERE / "Q1-object-o3-press-demos-ema"
RUNS = {
    "Q1 (O3 continued on press-expert demos)": sorted(Q1.glob("closed-loop-*.jsonl")),
    "O3 (results/object-e2-recipe, results/object-more-episodes)": [
        pathlib.Path("results/object-e2-recipe/O3-object-o2-continued-ema/closed-loop.jsonl"),
        pathlib.Path("results/object-more-episodes/unseen-25-29.jsonl")],
}

demos_lines([("press expert (demos.json)", HERE / "demos.json"),
             ("default expert (results/object-e2-recipe/demos.json)", pathlib.Path("results/object-e2-recipe/demos.json"))])
compare_runs({k: v for k, v in RUNS.items() if v}, GROUPS)

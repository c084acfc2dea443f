"""results/ou-noise-demos/summary.txt from run.sh's files (run from the repository root): the demos
(expert success per task with OU xyz noise 0.3, rho 0.9, against the usual iid 0.2 collection of
session 30 on the same VM type: results/widen-e2/demos.json), then U1 (F1's recipe on those demos)
against F1 (results/more-layouts: F1's episodes on this VM type, AMD EPYC), W2 (results/widen-e2)
and F1's other seeds (results/seed-spread) on the unseen init states 45-49 and 25-29: tallies per
group and per task, Fisher's exact test (two-sided) on the episodes both runs have, shared
successes. Contact: episodes whose minimum finger-to-bowl surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from seen_unseen import F1_RECIPE_GROUPS, compare_runs, demos_lines, f1_recipe_runs  # noqa: E402

HERE = pathlib.Path("results/ou-noise-demos")
U1_DIR = HERE / "U1-spatial-e2-ou-demos-ema"
RUNS = {"U1 (F1's recipe on OU-noise demos)": [U1_DIR / "closed-loop-45-49.jsonl", U1_DIR / "closed-loop-25-29.jsonl"],
        **f1_recipe_runs()}

demos_lines([("OU 0.3, rho 0.9 (demos.json)", HERE / "demos.json"),
             ("iid 0.2 (results/widen-e2/demos.json)", pathlib.Path("results/widen-e2/demos.json"))])
compare_runs(RUNS, F1_RECIPE_GROUPS)

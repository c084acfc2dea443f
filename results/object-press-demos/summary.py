"""results/object-press-demos/summary.txt from run.sh's files (run from the repository root): the
demos (expert success per task with the press expert, against the default expert's LIBERO-Object
collection: results/object-e2-recipe/demos.json), then Q1 (O3 continued on the press demos)
against O3 (results/object-e2-recipe: init states 45-49; results/object-more-episodes: 25-29) on
the unseen init states 45-49 and 25-29 (and Q1's second seed, Q1s1, where run: run.sh
SEEDS=1): tallies per group and per task, Fisher's exact test (two-sided) on the episodes both
runs have, shared successes (contact: episodes whose minimum
finger-to-object surface distance reached 0); then the grasp traces of both runs on 45-49
(run.sh step 4), summarised as results/grasp-failures/summary.py does."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import F1_RECIPE_GROUPS as GROUPS, compare_runs, demos_lines, grasp_failures_summary, fisher_lines  # noqa: E402

traces = grasp_failures_summary()  # results/grasp-failures/summary.py: trace_report()

HERE = pathlib.Path("results/object-press-demos")
Q1 = HERE / "Q1-object-o3-press-demos-ema"
Q1S1 = HERE / "Q1s1-object-o3-press-demos-seed1-ema"
RUNS = {
    "Q1 (O3 continued on press-expert demos)": sorted(Q1.glob("closed-loop-*.jsonl")),
    "Q1s1 (Q1's recipe, seed 1)": sorted(Q1S1.glob("closed-loop-*.jsonl")),
    "O3 (results/object-e2-recipe, results/object-more-episodes)": [
        pathlib.Path("results/object-e2-recipe/O3-object-o2-continued-ema/closed-loop.jsonl"),
        pathlib.Path("results/object-more-episodes/unseen-25-29.jsonl")],
}

demos_lines([("press expert (demos.json)", HERE / "demos.json"),
             ("default expert (results/object-e2-recipe/demos.json)", pathlib.Path("results/object-e2-recipe/demos.json"))])
runs = compare_runs({k: v for k, v in RUNS.items() if v}, GROUPS)
# Q1s1 against O3 as well (compare_runs set Q1 against every run), and both seeds pooled
q1, q1s1, o3 = list(RUNS)
if q1s1 in runs:
    print()
    print("# Q1s1 against O3: Fisher's exact test (two-sided)")
    fisher_lines({q1s1: runs[q1s1], o3: runs[o3]}, GROUPS)
    both = [r for n in (q1, q1s1) for r in runs[n].values()]
    a, b = sum(r["success"] for r in both), sum(r["success"] for r in runs[o3].values())
    print(f"the press recipe over both seeds: {a}/{len(both)} ({100 * a / len(both):.1f} %) vs O3 {b}/{len(runs[o3])}, "
          f"p = {fisher_p(a, len(both), b, len(runs[o3])):.1e}")

for name, pattern in (("Q1", "Q1-45-49.trace.jsonl"), ("O3", "O3-45-49.trace.jsonl")):
    if report := traces.trace_report(name, HERE, pattern):
        print(report)

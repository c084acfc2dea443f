"""results/object-proprio/summary.txt from run.sh's files (run from the repository root): V1 (Q1's
recipe with the gripper-state input, --proprio gripper; and its second seed, V1s1, where run:
run.sh SEEDS=1) against Q1 and Q1s1 (results/object-press-demos: the same recipe, image only, on
the same demos) and R1 (results/object-grip-noise) on the unseen init states 45-49 and 25-29:
tallies per group and per task, Fisher's exact test (two-sided) on the episodes both runs have;
then V1's grasp traces on 45-49 (run.sh step 4) beside Q1's, summarised as
results/grasp-failures/summary.py does."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import F1_RECIPE_GROUPS as GROUPS, compare_runs, demos_lines, episodes, grasp_failures_summary  # noqa: E402

traces = grasp_failures_summary()  # results/grasp-failures/summary.py: trace_report()

HERE = pathlib.Path("results/object-proprio")
PRESS = pathlib.Path("results/object-press-demos")
RUNS = {
    "V1 (Q1's recipe with the gripper state input)": sorted((HERE / "V1-object-o3-press-demos-proprio-ema").glob("closed-loop-*.jsonl")),
    "V1s1 (V1's recipe, seed 1)": sorted((HERE / "V1s1-object-o3-press-demos-proprio-seed1-ema").glob("closed-loop-*.jsonl")),
    "Q1 (image only: results/object-press-demos)": sorted((PRESS / "Q1-object-o3-press-demos-ema").glob("closed-loop-*.jsonl")),
    "Q1s1 (image only, seed 1)": sorted((PRESS / "Q1s1-object-o3-press-demos-seed1-ema").glob("closed-loop-*.jsonl")),
    "R1 (results/object-grip-noise)": sorted(pathlib.Path(
        "results/object-grip-noise/R1-object-o3-press-grip-demos-ema").glob("closed-loop-*.jsonl")),
}

demos_lines([("press expert (demos.json)", HERE / "demos.json"),
             ("press expert (results/object-press-demos/demos.json)", PRESS / "demos.json")])
runs = compare_runs({k: v for k, v in RUNS.items() if v}, GROUPS)
v1, v1s1, q1, q1s1 = list(RUNS)[:4]
new = [r for n in (v1, v1s1) if n in runs for r in runs[n].values()]
old = [r for n in (q1, q1s1) for r in episodes(RUNS[n]).values()]
a, b = sum(r["success"] for r in new), sum(r["success"] for r in old)
print()
print(f"with the gripper state, every seed run: {a}/{len(new)} ({100 * a / len(new):.1f} %) vs image only (Q1, Q1s1) "
      f"{b}/{len(old)} ({100 * b / len(old):.1f} %), p = {fisher_p(a, len(new), b, len(old)):.1e}")

for name, here, pattern in (("V1", HERE, "V1-45-49.trace.jsonl"), ("Q1", PRESS, "Q1-45-49.trace.jsonl")):
    if report := traces.trace_report(name, here, pattern):
        print(report)

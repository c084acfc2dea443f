"""results/object-grip-noise/summary.txt from run.sh's files (run from the repository root): the
demos (expert success per task with the press expert and --grip-noise 0.15, and how many demos
hold a gripper release, against the same collection without the releases:
results/object-press-demos/demos.json), then R1 (O3 continued on those demos; and its second seed,
R1s1, where run: run.sh SEEDS=1) against Q1 (the same recipe on the release-free press demos:
results/object-press-demos; its two seeds pooled against R1's) and O3 on the unseen init
states 45-49 and 25-29: tallies per group and per task, Fisher's exact test (two-sided) on the
episodes both runs have; then R1's grasp traces on 45-49 (run.sh step 4) beside Q1's, summarised
as results/grasp-failures/summary.py does; then the close-hold diagnostic on Q1 (run.sh step 6:
--diagnostic-action-filter close_hold=10, not the AR target's own success) against Q1's plain run
on the same episodes."""
import json
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import F1_RECIPE_GROUPS as GROUPS, compare_runs, demos_lines, grasp_failures_summary, episodes, paired, tally_line  # noqa: E402

traces = grasp_failures_summary()  # results/grasp-failures/summary.py: trace_report()

HERE = pathlib.Path("results/object-grip-noise")
PRESS = pathlib.Path("results/object-press-demos")
R1 = HERE / "R1-object-o3-press-grip-demos-ema"
R1S1 = HERE / "R1s1-object-o3-press-grip-demos-seed1-ema"
RUNS = {
    "R1 (O3 continued on press demos with gripper releases)": sorted(R1.glob("closed-loop-*.jsonl")),
    "R1s1 (R1's recipe, seed 1)": sorted(R1S1.glob("closed-loop-*.jsonl")),
    "Q1 (O3 continued on press demos: results/object-press-demos)": sorted(
        (PRESS / "Q1-object-o3-press-demos-ema").glob("closed-loop-*.jsonl")),
    "O3 (results/object-e2-recipe, results/object-more-episodes)": [
        pathlib.Path("results/object-e2-recipe/O3-object-o2-continued-ema/closed-loop.jsonl"),
        pathlib.Path("results/object-more-episodes/unseen-25-29.jsonl")],
}

demos_lines([("press expert, --grip-noise 0.15 (demos.json)", HERE / "demos.json"),
             ("press expert (results/object-press-demos/demos.json)", PRESS / "demos.json")])
if (HERE / "demos.json").exists():
    tasks = json.loads((HERE / "demos.json").read_text())["tasks"]
    n = sum(t["demos"] for t in tasks)
    with_release = sum(t.get("demos_with_release", 0) for t in tasks)
    steps = sum(t.get("release_steps", 0) for t in tasks)
    print(f"  demos with a gripper release: {with_release}/{n}; released (executed open, labelled closed) "
          f"steps {steps}, {steps / max(n, 1):.1f} per demo; per task "
          + " ".join(f"{t.get('demos_with_release', 0)}/{t['demos']}" for t in tasks))
print()
runs = compare_runs({k: v for k, v in RUNS.items() if v}, GROUPS)
r1, r1s1, q1 = list(RUNS)[:3]
if r1s1 in runs:  # both seeds pooled against Q1's two seeds (results/object-press-demos)
    q1s1 = episodes(sorted((PRESS / "Q1s1-object-o3-press-demos-seed1-ema").glob("closed-loop-*.jsonl")))
    new = [r for n in (r1, r1s1) for r in runs[n].values()]
    old = list(runs[q1].values()) + list(q1s1.values())
    a, b = sum(r["success"] for r in new), sum(r["success"] for r in old)
    print()
    print(f"the release recipe over both seeds: {a}/{len(new)} ({100 * a / len(new):.1f} %) vs the press recipe "
          f"(Q1, Q1s1) {b}/{len(old)} ({100 * b / len(old):.1f} %), p = {fisher_p(a, len(new), b, len(old)):.1e}")

for name, here, pattern in (("R1", HERE, "R1-45-49.trace.jsonl"), ("Q1", PRESS, "Q1-45-49.trace.jsonl")):
    if report := traces.trace_report(name, here, pattern):
        print(report)

hold = HERE / "Q1-close-hold10-45-49.jsonl"
if hold.exists():
    plain = episodes(PRESS / "Q1-object-o3-press-demos-ema" / "closed-loop-45-49.jsonl")
    held = episodes(hold)
    keys = sorted(set(plain) & set(held))
    wa, wb, both, p = paired(plain, held, keys)
    print()
    print("# the close-hold diagnostic (run.sh step 6; --diagnostic-action-filter close_hold=10) on Q1, init states 45-49")
    for label, run in (("Q1 plain", plain), ("Q1 + close hold 10", held)):
        print(tally_line(label, {k: run[k] for k in keys}, 18))
    print(f"Fisher's exact test (two-sided): {wa}/{len(keys)} vs {wb}/{len(keys)}, p = {p:.3f}; "
          f"succeed in both {both}, plain only {wa - both}, with the hold only {wb - both}")

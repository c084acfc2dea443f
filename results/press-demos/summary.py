"""results/press-demos/summary.txt from run.sh's files (run from the repository root): the demos
(expert success per task with the press expert, against the usual default-expert collection on
the same VM type: results/seed-spread/demos-session33.json), then P1 (F1's recipe on press demos)
against F1 (results/more-layouts: F1's episodes on this VM type, AMD EPYC), W2 (results/widen-e2)
and F1's other seeds (results/seed-spread) on the unseen init states 45-49 and 25-29: tallies per
group and per task, Fisher's exact test (two-sided) on the episodes both runs have, shared
successes. Contact: episodes whose minimum finger-to-bowl surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from seen_unseen import F1_RECIPE_GROUPS, compare_runs, demos_lines, f1_recipe_runs  # noqa: E402

HERE = pathlib.Path("results/press-demos")
P1_DIR = HERE / "P1-spatial-e2-press-demos-ema"
RUNS = {"P1 (F1's recipe on press-expert demos)": sorted(P1_DIR.glob("closed-loop-*.jsonl")), **f1_recipe_runs()}

demos_lines([("press expert (demos.json)", HERE / "demos.json"),
             ("default expert (results/seed-spread/demos-session33.json)", pathlib.Path("results/seed-spread/demos-session33.json"))])
runs = compare_runs({k: v for k, v in RUNS.items() if v}, F1_RECIPE_GROUPS)

# P1 against F1's recipe pooled over its seeds (F1, F1s1, F1s2, F1s3; W2 left out), per group
from diagnostics import fisher_p  # noqa: E402

print()
print("# P1 against F1's recipe pooled over its seeds (F1, F1s1-3), per group: Fisher's exact test (two-sided)")
P1_LABEL = next(iter(RUNS))
both = [i for g in F1_RECIPE_GROUPS.values() for i in g]
for g, inits in {**F1_RECIPE_GROUPS, "both": both}.items():
    need = 50 if g != "both" else 100  # a pooled run counts where it has the whole group
    mine = [r for k, r in runs.get(P1_LABEL, {}).items() if k[1] in inits]
    seeds = [[r for k, r in rs.items() if k[1] in inits] for name, rs in runs.items() if name.startswith("F1")]
    pooled = [r for rs in seeds if len(rs) == need for r in rs]
    if len(mine) == need and pooled:
        a, b = sum(r["success"] for r in mine), sum(r["success"] for r in pooled)
        print(f"{g}: P1 {a}/{len(mine)} ({100 * a / len(mine):.0f} %) vs the recipe {b}/{len(pooled)} "
              f"({100 * b / len(pooled):.1f} %), p = {fisher_p(a, len(mine), b, len(pooled)):.3f}")

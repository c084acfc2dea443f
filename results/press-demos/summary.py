"""results/press-demos/summary.txt from run.sh's files (run from the repository root): the demos
(expert success per task with the press expert, against the usual default-expert collection on
the same VM type: results/seed-spread/demos-session33.json), then P1 (F1's recipe on press demos)
against F1 (results/more-layouts: F1's episodes on this VM type, AMD EPYC), W2 (results/widen-e2)
and F1's other seeds (results/seed-spread) on the unseen init states 45-49 and 25-29: tallies per
group and per task, Fisher's exact test (two-sided) on the episodes both runs have, shared
successes; P1's further seeds (run.sh step 4: P1s1) against the same runs, and each press run and
the press recipe pooled over its seeds against F1's recipe pooled over its seeds. Contact:
episodes whose minimum finger-to-bowl surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import F1_RECIPE_GROUPS, compare_runs, demos_lines, f1_recipe_runs, fisher_lines  # noqa: E402

HERE = pathlib.Path("results/press-demos")
# P1 and its further seeds (run.sh step 4; a seed not run yet has no closed-loop files and is left out)
P1_DIRS = {"P1 (F1's recipe on press-expert demos)": HERE / "P1-spatial-e2-press-demos-ema",
           "P1s1 (P1's recipe, seed 1)": HERE / "P1s1-spatial-e2-press-demos-seed1-ema"}
P1_RUNS = {k: sorted(d.glob("closed-loop-*.jsonl")) for k, d in P1_DIRS.items()}
RUNS = {**P1_RUNS, **f1_recipe_runs()}

demos_lines([("press expert (demos.json)", HERE / "demos.json"),
             ("default expert (results/seed-spread/demos-session33.json)", pathlib.Path("results/seed-spread/demos-session33.json"))])
runs = compare_runs({k: v for k, v in RUNS.items() if v}, F1_RECIPE_GROUPS)
press = [k for k in P1_RUNS if k in runs]
f1s = [k for k in runs if k not in P1_RUNS]

# P1's further seeds against each of F1's recipe runs (compare_runs set P1 against every run)
for k in press[1:]:
    print()
    print(f"# {k.split()[0]} against F1's recipe runs: Fisher's exact test (two-sided)")
    fisher_lines({k: runs[k], **{f: runs[f] for f in f1s}}, F1_RECIPE_GROUPS)

# each press run, and the press recipe pooled over its seeds, against F1's recipe pooled over its
# seeds (F1, F1s1-3; W2 left out), per group
print()
print("# the press runs against F1's recipe pooled over its seeds (F1, F1s1-3), per group: Fisher's exact test (two-sided)")
both = [i for g in F1_RECIPE_GROUPS.values() for i in g]


def pooled(names, inits, need):
    """The episodes in INITS of each run of NAMES that has all NEED of them, pooled."""
    parts = [[r for k, r in runs[n].items() if k[1] in inits] for n in names]
    return [r for rs in parts if len(rs) == need for r in rs]


for g, inits in {**F1_RECIPE_GROUPS, "both": both}.items():
    need = 50 if g != "both" else 100  # a pooled run counts where it has the whole group
    recipe = pooled([n for n in f1s if n.startswith("F1")], inits, need)
    mine = [(n.split()[0], pooled([n], inits, need)) for n in press]
    if len(press) > 1:
        mine.append((f"the press recipe ({', '.join(n.split()[0] for n in press)})", pooled(press, inits, need)))
    for label, rs in mine:
        if rs and recipe:
            a, b = sum(r["success"] for r in rs), sum(r["success"] for r in recipe)
            p = fisher_p(a, len(rs), b, len(recipe))
            print(f"{g}: {label} {a}/{len(rs)} ({100 * a / len(rs):.0f} %) vs the recipe {b}/{len(recipe)} "
                  f"({100 * b / len(recipe):.1f} %), p {'= %.3f' % p if p >= 0.001 else '< 0.001'}")

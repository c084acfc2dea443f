"""results/widen-e2/summary.txt from run.sh's JSONL files (run from the repository root): W2 (E2
widened 2x, then F1's recipe) against F1 (the same recipe at E2's width: results/round1-ablation)
on the unseen init states 45-49 and 25-29, F1's episodes from the same VM type
(results/more-layouts, AMD EPYC); E2 (the start of both; results/continuation, AMD EPYC) and W1
(F1 widened 2x, a pilot on G1's data: results/widen) on 45-49 for reference. Tallies per group and
per task, Fisher's exact test (two-sided) on the episodes both runs have. Contact: episodes whose
minimum finger-to-bowl surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from seen_unseen import compare_runs, episodes, wins  # noqa: E402

ML = pathlib.Path("results/more-layouts")
W2_DIR = pathlib.Path("results/widen-e2/W2-spatial-e2-widened-x2-f1-recipe-ema")
RUNS = {
    "W2 (E2 widened 2x to hidden 256, + F1's recipe)": [W2_DIR / "closed-loop-45-49.jsonl", W2_DIR / "closed-loop-25-29.jsonl"],
    "F1 (E2 + F1's recipe, hidden 128)": [ML / "F1-closed-loop-45-49.jsonl", ML / "F1-closed-loop-25-29.jsonl"],
    "E2 (the start of both, hidden 128)": [pathlib.Path("results/continuation/E2-closed-loop-this-vm.jsonl")],
    "W1 (F1 widened 2x, + 1937 steps on G1's data)": [pathlib.Path("results/widen/W1-spatial-f1-widened-x2-ema/closed-loop.jsonl")],
}
GROUPS = {"45-49": range(45, 50), "25-29": range(25, 30)}


runs = compare_runs(RUNS, GROUPS)
print()
print("# ../more-layouts' pairs on the same 100 episodes: successes shared with F1")
f1 = runs["F1 (E2 + F1's recipe, hidden 128)"]
for name in ("G1", "G2"):
    g = episodes(sorted(ML.glob(f"{name}-*/closed-loop.jsonl")))
    keys = [k for k in g if k in f1]
    both = sum(bool(g[k]["success"]) and bool(f1[k]["success"]) for k in keys)
    print(f"{name} vs F1: {wins(g)}/{len(keys)} vs {wins(f1)}/{len(keys)}; succeed in both {both}, "
          f"{name} only {wins(g) - both}, F1 only {sum(bool(f1[k]['success']) for k in keys) - both}")
print()
repeat = episodes(pathlib.Path("results/widen-e2/F1-closed-loop-45-this-vm.jsonl"))
keys = [k for k in repeat if k in f1]
if keys:
    same = sum(repeat[k]["actions_sha256"] == f1[k]["actions_sha256"] for k in keys)
    print(f"# F1 on init state 45 on this VM vs its committed EPYC episodes (results/more-layouts): "
          f"identical executed actions in {same}/{len(keys)}; successes {sum(bool(repeat[k]['success']) for k in keys)} "
          f"here, {sum(bool(f1[k]['success']) for k in keys)} there; the same outcome in "
          f"{sum(bool(repeat[k]['success']) == bool(f1[k]['success']) for k in keys)}/{len(keys)}")
else:
    print("# F1's repeat check on this VM: not run yet (run.sh step 4)")

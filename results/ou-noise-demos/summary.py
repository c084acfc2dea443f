"""results/ou-noise-demos/summary.txt from run.sh's files (run from the repository root): the demos
(expert success per task with OU xyz noise 0.3, rho 0.9, against the usual iid 0.2 collection of
session 30 on the same VM type: results/widen-e2/demos.json), then U1 (F1's recipe on those demos)
against F1 (results/more-layouts: F1's episodes on this VM type, AMD EPYC), W2 (results/widen-e2)
and F1's other seeds (results/seed-spread) on the unseen init states 45-49 and 25-29: tallies per
group and per task, Fisher's exact test (two-sided) on the episodes both runs have, shared
successes. Contact: episodes whose minimum finger-to-bowl surface distance reached 0."""
import json
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from seen_unseen import compare_runs  # noqa: E402

HERE = pathlib.Path("results/ou-noise-demos")
ML = pathlib.Path("results/more-layouts")
SS = pathlib.Path("results/seed-spread")
U1_DIR = HERE / "U1-spatial-e2-ou-demos-ema"
RUNS = {
    "U1 (F1's recipe on OU-noise demos)": [U1_DIR / "closed-loop-45-49.jsonl", U1_DIR / "closed-loop-25-29.jsonl"],
    "F1 (F1's recipe, seed 0)": [ML / "F1-closed-loop-45-49.jsonl", ML / "F1-closed-loop-25-29.jsonl"],
    "F1s1 (F1's recipe, seed 1)": [SS / "F1s1-spatial-e2-demos-only-seed1-ema/closed-loop.jsonl"],
    **{f"F1s{s} (F1's recipe, seed {s})": sorted((SS / f"F1s{s}-spatial-e2-demos-only-seed{s}-ema").glob("closed-loop-*.jsonl"))
       for s in (2, 3)},
    "W2 (F1's recipe, E2 widened 2x)": [pathlib.Path("results/widen-e2/W2-spatial-e2-widened-x2-f1-recipe-ema/closed-loop.jsonl")],
}
GROUPS = {"45-49": range(45, 50), "25-29": range(25, 30)}

print("# the demos: successes / attempts per task (wasd_sim.collect --summary-only)")
for label, path in (("OU 0.3, rho 0.9 (demos.json)", HERE / "demos.json"),
                    ("iid 0.2 (results/widen-e2/demos.json)", pathlib.Path("results/widen-e2/demos.json"))):
    if not path.exists():
        print(f"  {label}: not collected yet (run.sh step 1)")
        continue
    d = json.loads(path.read_text())
    per = " ".join(f"{t['successes']}/{t['attempts']}" for t in sorted(d["tasks"], key=lambda t: t["task_id"]))
    print(f"  {label}: {d['successes']}/{d['attempts']} ({100 * d['successes'] / d['attempts']:.1f} %); per task {per}")
print()

compare_runs(RUNS, GROUPS)

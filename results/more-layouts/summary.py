"""results/more-layouts/summary.txt from run.sh's JSONL files (run from the repository root):
G1 (E2 + 4860 steps on 20 demos per task + up to 15 more from init states 30-44), G2 (the same data,
8614 steps: F1's passes) and F1 (E2 + 4860 steps on the 20 demos per task alone:
results/round1-ablation) on the unseen init states 25-29 and 45-49, all on this machine: tallies per
group and per task, Fisher's exact test (two-sided) on the same episodes for each pair; then G1 and
G2 against F1's committed runs on the session-27 Xeon (the same init states, another CPU: rates, not
paired episodes), and this machine's F1 episodes against those (identical executed actions,
successes). Contact: episodes whose minimum finger-to-bowl surface
distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import episodes, paired, per_task, tally_line, wins  # noqa: E402

HERE = pathlib.Path("results/more-layouts")
R1 = pathlib.Path("results/round1-ablation/F1-spatial-e2-demos-only-ema")
RUNS = {
    "G1 (E2 + 4860 steps, 20 demos per task + the extra from 30-44)": [HERE / "G1-spatial-e2-more-layouts-ema/closed-loop.jsonl"],
    "G2 (E2 + 8614 steps, G1's data)": [HERE / "G2-spatial-e2-more-layouts-equal-passes-ema/closed-loop.jsonl"],
    "F1 (E2 + 4860 steps, 20 demos per task)": [HERE / "F1-closed-loop-45-49.jsonl", HERE / "F1-closed-loop-25-29.jsonl"],
}
G1, G2, F1 = RUNS
GROUPS = {"25-29": range(25, 30), "45-49": range(45, 50)}


runs = {name: episodes(paths) for name, paths in RUNS.items()}
for name, run in runs.items():
    hashes = {r["model_hashes"]["target"][:8] for r in run.values()}
    print(f"# {name}: target {', '.join(sorted(hashes)) or '(not run yet)'}")
    for g, inits in GROUPS.items():
        part = {k: r for k, r in run.items() if k[1] in inits}
        print(tally_line(g, part, 8))
    print(tally_line("both", run, 8))
print()
print("# Fisher's exact test (two-sided), on the episodes both runs have")
for a, b in [(G1, F1), (G2, F1), (G2, G1)]:
    ra, rb = runs[a], runs[b]
    for g, inits in {**GROUPS, "both": None}.items():
        keys = [k for k in ra if k in rb and (inits is None or k[1] in inits)]
        if keys:
            wa, wb, _, p = paired(ra, rb, keys)
            print(f"{a.split()[0]} vs {b.split()[0]}, {g}: {wa}/{len(keys)} vs {wb}/{len(keys)}, p = {p:.3f}")
print()
print("# G1 and G2 here against F1's committed runs on the session-27 Xeon (results/round1-ablation), same init states")
there = {k: r for k, r in episodes([R1 / "closed-loop.jsonl", R1 / "closed-loop-45-49.jsonl"]).items() if k[1] >= 25}
for name in (G1, G2):
    for g, inits in {**GROUPS, "both": None}.items():
        a = {k: r for k, r in runs[name].items() if inits is None or k[1] in inits}
        b = {k: r for k, r in there.items() if inits is None or k[1] in inits}
        if a and b:
            print(f"{name.split()[0]} (here) vs F1 (Xeon), {g}: {wins(a)}/{len(a)} vs {wins(b)}/{len(b)}, "
                  f"p = {fisher_p(wins(a), len(a), wins(b), len(b)):.3f}")
print(f"F1 (Xeon) per task, both: {per_task(there)}")
here = runs[F1]
keys = [k for k in here if k in there]
if keys:
    same = sum(here[k]["actions_sha256"] == there[k]["actions_sha256"] for k in keys)
    print(f"F1 here vs F1 on the Xeon, {len(keys)} shared episodes: identical executed actions in {same}; "
          f"successes {sum(bool(here[k]['success']) for k in keys)} here, {sum(bool(there[k]['success']) for k in keys)} there")
else:
    print("F1 on this machine: not run yet (run.sh step 4)")
if 0 < len(here) < 100:
    print(f"F1 on this machine: {len(here)} of the 100 episodes run (run.sh step 4 resumes)")

"""results/round1-ablation/summary.txt from run.sh's JSONL files (run from the repository root):
E2 (results/spatial-more-episodes: seen/ for 0-4, dagger-states/ for 5-9, closed-loop/ for 25-29,
its config libero-spatial-ar), E3 (E2 + demos + round 1) and F1 (E2 + demos alone) on DAgger round
1's start states 0-9 and the unseen 25-29, all on this machine: tallies per group and per task,
Fisher's exact test (two-sided) of each pair on the same episodes; then F1 on the unseen 45-49
against E2's and E3's 45-49 runs on the session-18 AMD EPYC VM (results/continuation), and F1's
100 unseen episodes against E2's (results/spatial-more-episodes). Contact: episodes whose minimum
finger-to-bowl surface distance reached 0."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import contacts, episodes, paired, per_task, tally_line, wins  # noqa: E402

MORE = pathlib.Path("results/spatial-more-episodes")
HERE = pathlib.Path("results/round1-ablation")
RUNS = {
    "E2 (demos + round 1)": ([MORE / "seen/libero_spatial.jsonl", MORE / "dagger-states/libero_spatial.jsonl",
                             MORE / "closed-loop/libero_spatial.jsonl"], "libero-spatial-ar"),
    "E3 (E2 + 4860 steps, demos + round 1)": ([HERE / "E3-closed-loop.jsonl"], None),
    "F1 (E2 + 4860 steps, demos alone)": ([HERE / "F1-spatial-e2-demos-only-ema/closed-loop.jsonl"], None),
}
GROUPS = {"0-9 (round 1's)": range(0, 10), "25-29 (unseen)": range(25, 30)}


# only the two groups' episodes (E2's seen/ file also holds init state 45)
runs = {name: {k: r for k, r in episodes(paths, config).items() if any(k[1] in g for g in GROUPS.values())}
        for name, (paths, config) in RUNS.items()}
for name, run in runs.items():
    hashes = {r["model_hashes"]["target"][:8] for r in run.values()}
    print(f"# {name}: target {', '.join(sorted(hashes)) or '(not run yet)'}")
    for g, inits in GROUPS.items():
        part = {k: r for k, r in run.items() if k[1] in inits}
        print(tally_line(g, part, 16))
    print(f"  {'both':16s} {wins(run):3d}/{len(run):<3d}")
print()
print("# Fisher's exact test (two-sided), on the episodes both runs have")
names = list(runs)
for i, a in enumerate(names):
    for b in names[i + 1:]:
        for g, inits in {**GROUPS, "both": None}.items():
            keys = [k for k in runs[a] if k in runs[b] and (inits is None or k[1] in inits)]
            if not keys:
                continue
            wa, wb, _, p = paired(runs[a], runs[b], keys)
            print(f"{a.split()[0]} vs {b.split()[0]}, {g}: {wa}/{len(keys)} vs {wb}/{len(keys)}, p = {p:.3f}")
print()
print("# F1 on the unseen 45-49 (here) against E2 and E3 on the AMD EPYC VM (results/continuation)")
late = episodes([HERE / "F1-spatial-e2-demos-only-ema/closed-loop-45-49.jsonl"])
if late:
    cont = pathlib.Path("results/continuation")
    refs = {"E2": episodes([cont / "E2-closed-loop-this-vm.jsonl"]),
            "E3": episodes([cont / "E3-spatial-e2-continued-ema/closed-loop.jsonl"])}
    print(f"F1 45-49: {wins(late)}/{len(late)}, contact {contacts(late)}; per task {per_task(late)}")
    for name, ref in refs.items():
        print(f"  vs {name} (EPYC) {wins(ref)}/{len(ref)}: p = {fisher_p(wins(late), len(late), wins(ref), len(ref)):.3f}")
    unseen = {**late, **{k: r for k, r in runs["F1 (E2 + 4860 steps, demos alone)"].items() if k[1] >= 25}}
    e2_unseen = {**refs["E2"], **{k: r for k, r in runs["E2 (demos + round 1)"].items() if k[1] >= 25}}
    print(f"unseen pooled (25-29 here + 45-49): F1 {wins(unseen)}/{len(unseen)}, E2 {wins(e2_unseen)}/{len(e2_unseen)} "
          f"(its 45-49 on the EPYC VM), p = {fisher_p(wins(unseen), len(unseen), wins(e2_unseen), len(e2_unseen)):.3f}")
else:
    print("not run yet (run.sh step 7)")

"""results/spatial-more-episodes/summary.txt from run.sh's JSONL files (run from the repository root):
1. the bundled configs on the unseen init states 25-29 (this run), on 45-49 (the earlier runs:
   results/e2-set for AR, WA AR and the trees, results/spatial-window for the chains: the same
   model files, checked by their hashes) and pooled: 100 unseen episodes per config; Fisher's exact
   test of each config against its target's AR run and of each chain against its tree;
2. per task, pooled;
3. the AR target on the init states it was trained from (0-4) against the unseen ones, and its
   init-state-45 episodes on this machine against the grid's (another VM): identical actions?
4. the AR target on init states 10-14: demo start states no DAgger rollout started from, split
   by whether the task's demo set has that init state (the expert failed on a few:
   models/libero_spatial/demos.json);
5. the AR target on init states 5-9 (demos + DAgger round 1, like 0-4) and 15-19 (demos only, like
   10-14): the start states of DAgger round 1 (0-9) against the demo-only ones (10-19), pooled."""
import json
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import decoding_line, fisher_p, rows  # noqa: E402

import seen_unseen  # noqa: E402  (beside this file)
from seen_unseen import wins  # noqa: E402

HERE = pathlib.Path("results/spatial-more-episodes")
NEW = HERE / "closed-loop/libero_spatial.jsonl"
SEEN = HERE / "seen/libero_spatial.jsonl"
DEMOS_ONLY = HERE / "seen-demos-only/libero_spatial.jsonl"
DAGGER_STATES = HERE / "dagger-states/libero_spatial.jsonl"
GRID = sorted(pathlib.Path("results/e2-set").glob("libero_spatial.shard*-of-2.jsonl"))
WINDOW = pathlib.Path("results/spatial-window/closed-loop/libero_spatial.jsonl")
# config name in this run -> (its 45-49 run's file(s), that run's config name)
EARLIER = {
    "libero-spatial-ar": (GRID, "libero-spatial-ar"),
    "libero-spatial-wa-ar": (GRID, "libero-spatial-wa-ar"),
    "libero-spatial-specvla-rho10": (GRID, "libero-spatial-specvla-rho10"),
    "libero-spatial-specvla-rho10-chain2": ([WINDOW], "specvla-rho10-chain2-w8"),
    "libero-spatial-wa-specdec-rho10": (GRID, "libero-spatial-wa-specdec-rho10"),
    "libero-spatial-wa-specdec-rho10-chain2": ([WINDOW], "wa-specdec-rho10-chain2-w8"),
}
# each config against its references: its target's AR run, the plain AR target, its tree
REFS = {
    "libero-spatial-wa-ar": ["libero-spatial-ar"],
    "libero-spatial-specvla-rho10": ["libero-spatial-ar"],
    "libero-spatial-specvla-rho10-chain2": ["libero-spatial-ar", "libero-spatial-specvla-rho10"],
    "libero-spatial-wa-specdec-rho10": ["libero-spatial-wa-ar", "libero-spatial-ar"],
    "libero-spatial-wa-specdec-rho10-chain2": ["libero-spatial-wa-ar", "libero-spatial-ar",
                                               "libero-spatial-wa-specdec-rho10"],
}


def by_config(paths):
    out = {}
    for r in rows([p for p in paths if pathlib.Path(p).exists()]):
        out.setdefault(r["config"], {})[(r["task"], r["episode"])] = r
    return out


def hashes(run):
    return {tuple(sorted(r["model_hashes"].items())) for r in run.values()}


new = by_config([NEW])
if not new:
    sys.exit(f"{NEW}: no episodes yet (run.sh step 1)")
earlier = {c: by_config(paths).get(name, {}) for c, (paths, name) in EARLIER.items()}
pooled = {c: {**earlier[c], **new.get(c, {})} for c in EARLIER}

print("# 1. success on LIBERO-Spatial, 10 tasks; 25-29 = this run, 45-49 = the earlier run of the same model files")
print(f"{'config':42s} {'25-29':>7s} {'45-49':>7s} {'pooled':>8s}  model files  25-29 vs 45-49")
for c in EARLIER:
    a, b = new.get(c, {}), earlier[c]
    same = "same" if a and b and hashes(a) == hashes(b) and len(hashes(a)) == 1 else "DIFFER"
    p = fisher_p(wins(a), len(a), wins(b), len(b)) if a and b else float("nan")
    print(f"{c:42s} {wins(a):3d}/{len(a):<3d} {wins(b):3d}/{len(b):<3d} {wins(pooled[c]):4d}/{len(pooled[c]):<3d}"
          f"  {same:11s}  p = {p:.3f}")
print()
print("# Fisher's exact test (two-sided), pooled 100 episodes each")
for c, refs in REFS.items():
    a, n = wins(pooled[c]), len(pooled[c])
    print(f"{c} {a}/{n}: " + "; ".join(
        f"vs {r} {wins(pooled[r])}/{len(pooled[r])} p = {fisher_p(a, n, wins(pooled[r]), len(pooled[r])):.3f}"
        for r in refs))
print()
print("# decoding totals, init states 25-29 (accepted length = 1 + accepted tokens / rounds)")
for c in EARLIER:
    if c in new:
        print(decoding_line(c, list(new[c].values()), actions=False))
print()
print("# 2. successes per task, pooled (tasks 0-9)")
for c in EARLIER:
    per = [sum(bool(r["success"]) for (t, _), r in pooled[c].items() if t == task) for task in range(10)]
    tot = [sum(1 for (t, _) in pooled[c] if t == task) for task in range(10)]
    print(f"{c:42s} " + " ".join(f"{s}/{n}" for s, n in zip(per, tot)))
print()
print("# 3. the AR target on the init states it was trained from (0-4: demos and DAgger round 1) vs unseen")
if SEEN.exists():
    seen_unseen.report("libero_spatial", NEW, GRID, SEEN, config="libero-spatial-ar")
else:
    print("not run yet (run.sh step 2)")
print()
print("# 4. the AR target on init states 10-14 (round 1 of DAgger drove 0-9; the demos start from 0-24)")
demo_only = by_config([DEMOS_ONLY]).get("libero-spatial-ar", {})
if demo_only:
    seen = {k: r for k, r in seen_unseen.episodes(SEEN, "libero-spatial-ar").items() if k[1] < 5}
    ar = pooled["libero-spatial-ar"]
    tasks = json.load(open("models/libero_spatial/demos.json"))["tasks"]
    has_demo = {(t["task_id"], i) for t in tasks for i in t["init_states"]}
    with_demo = {k: r for k, r in demo_only.items() if k in has_demo}
    without = {k: r for k, r in demo_only.items() if k not in has_demo}
    print(f"10-14 with a demo from that init state: {wins(with_demo)}/{len(with_demo)}; "
          f"vs seen 0-4 (demos + DAgger) {wins(seen)}/{len(seen)} p = {fisher_p(wins(with_demo), len(with_demo), wins(seen), len(seen)):.3f}; "
          f"vs unseen pooled {wins(ar)}/{len(ar)} p = {fisher_p(wins(with_demo), len(with_demo), wins(ar), len(ar)):.3f}")
    print(f"10-14 where the expert failed (no demo): {wins(without)}/{len(without)} {sorted(without)}")
    print("10-14 per task: " + seen_unseen.per_task(demo_only))
else:
    print("not run yet (run.sh step 4)")
print()
print("# 5. DAgger round 1's start states (0-9: demos + round 1) against demo-only ones (10-19)")
extra = by_config([DAGGER_STATES]).get("libero-spatial-ar", {})
if extra and demo_only:
    seen_all = {**seen_unseen.episodes(SEEN, "libero-spatial-ar"), **demo_only, **extra}
    round1 = {k: r for k, r in seen_all.items() if k[1] < 10}
    later = {k: r for k, r in seen_all.items() if 10 <= k[1] < 20}
    later_demo = {k: r for k, r in later.items() if k in has_demo}
    for lo, hi in ((0, 5), (5, 10), (10, 15), (15, 20)):
        part = {k: r for k, r in seen_all.items() if lo <= k[1] < hi}
        print(f"init states {lo}-{hi - 1}: {wins(part)}/{len(part)}")
    print(f"0-9 (round 1's): {wins(round1)}/{len(round1)}; 10-19 (demos only): {wins(later)}/{len(later)}, "
          f"{wins(later_demo)}/{len(later_demo)} where a demo starts; p = "
          f"{fisher_p(wins(round1), len(round1), wins(later), len(later)):.3f} (all 10-19), "
          f"{fisher_p(wins(round1), len(round1), wins(later_demo), len(later_demo)):.3f} (with a demo); "
          f"0-9 vs unseen pooled {wins(ar)}/{len(ar)} p = {fisher_p(wins(round1), len(round1), wins(ar), len(ar)):.3f}")
    for name, run in (("0-9", round1), ("10-19", later)):
        print(f"{name} per task: " + seen_unseen.per_task(run))
else:
    print("not run yet (run.sh steps 4 and 5)")

"""One AR target's success on unseen against seen init states (results/{spatial,object}-more-episodes):

    python seen_unseen.py SUITE NEW_UNSEEN.jsonl OLD_UNSEEN.jsonl SEEN.jsonl

NEW_UNSEEN: init states 25-29 (this machine); OLD_UNSEEN: the earlier 45-49 run (another VM);
SEEN: init states 0-4 (its demos' and DAgger round's start states) plus 45 (the cross-machine
repeat: the same episodes as OLD_UNSEEN's init state 45). Each file holds one config's episodes.
Prints the tallies, Fisher's exact test (two-sided) of seen against pooled unseen, per task, and
how many init-state-45 episodes repeat the earlier run's executed actions."""
import json
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
from diagnostics import decoding_line, fisher_p, rows  # noqa: E402


def episodes(paths, config=None):
    """(task, init state) -> row of CONFIG's episodes in PATHS (a path or a list of them); without
    CONFIG the files must hold one config only."""
    paths = [p for p in ([paths] if isinstance(paths, (str, pathlib.Path)) else paths) if pathlib.Path(p).exists()]
    rs = [r for r in rows(paths) if config is None or r["config"] == config]
    configs = {r["config"] for r in rs}
    if len(configs) > 1:
        sys.exit(f"{paths}: several configs {sorted(configs)}; name one")
    return {(r["task"], r["episode"]): r for r in rs}


def wins(run):
    return sum(bool(r["success"]) for r in run.values())


def per_task(run):
    return " ".join(f"{sum(bool(r['success']) for (t, _), r in run.items() if t == task)}"
                    f"/{sum(1 for (t, _) in run if t == task)}" for task in range(10))


def contacts(run):
    """Episodes whose minimum finger-to-object surface distance reached 0."""
    return sum(r["min_finger_object_m"] <= 0 for r in run.values())


def tally_line(label, run, width):
    """One run's tally line in the results/*/summary.py files: LABEL (padded to WIDTH), successes,
    contacts and successes per task."""
    return f"  {label:{width}s} {wins(run):3d}/{len(run):<3d}  contact {contacts(run):3d}  per task {per_task(run)}"


def paired(ra, rb, keys):
    """Two runs on the same episodes KEYS: (successes of RA, of RB, of both, Fisher's exact p,
    two-sided)."""
    wa = sum(bool(ra[k]["success"]) for k in keys)
    wb = sum(bool(rb[k]["success"]) for k in keys)
    both = sum(bool(ra[k]["success"]) and bool(rb[k]["success"]) for k in keys)
    return wa, wb, both, fisher_p(wa, len(keys), wb, len(keys))


def group_tallies(runs, groups, width=6):
    """Print each run of RUNS (label -> episodes) with its target hash and a tally line per group of
    init states in GROUPS (label -> range), then pooled ("both") where a run has over 50 episodes;
    labels padded to WIDTH."""
    for name, run in runs.items():
        hashes = {r["model_hashes"]["target"][:8] for r in run.values()}
        print(f"# {name}: target {', '.join(sorted(hashes)) or '(not run yet)'}")
        for g, inits in {**groups, "both": None}.items():
            part = {k: r for k, r in run.items() if inits is None or k[1] in inits}
            if part and (inits is not None or len(part) > 50):
                print(tally_line(g, part, width))


def fisher_lines(runs, groups, all_pairs=False):
    """Print the first run of RUNS against each other one (ALL_PAIRS: every pair, in order) on the
    episodes both have, per group of GROUPS and pooled (over 50 episodes): successes, Fisher's exact
    p (two-sided), shared successes. Runs are named by their label's first word."""
    names = list(runs)
    pairs = [(x, y) for i, x in enumerate(names) for y in names[i + 1:]] if all_pairs else \
        [(names[0], y) for y in names[1:]]
    for ra, rb in pairs:
        a, b = ra.split()[0], rb.split()[0]
        for g, inits in {**groups, "both": None}.items():
            keys = [k for k in runs[ra] if k in runs[rb] and (inits is None or k[1] in inits)]
            if keys and (inits is not None or len(keys) > 50):
                wa, wb, both, p = paired(runs[ra], runs[rb], keys)
                print(f"{a} vs {b}, {g}: {wa}/{len(keys)} vs {wb}/{len(keys)}, "
                      f"p = {p:.3f}; succeed in both {both}, {a} only {wa - both}, {b} only {wb - both}")


def compare_runs(run_paths, groups):
    """RUN_PATHS (label -> closed-loop JSONL paths), each run's episodes in GROUPS' init states:
    group_tallies, then fisher_lines under a header; returns label -> episodes."""
    runs = {name: {k: r for k, r in episodes(paths).items() if any(k[1] in g for g in groups.values())}
            for name, paths in run_paths.items()}
    group_tallies(runs, groups)
    print()
    print("# Fisher's exact test (two-sided), on the episodes both runs have")
    fisher_lines(runs, groups)
    return runs


# F1's recipe on the usual demos (results/round1-ablation's command): F1's episodes on the AMD EPYC
# VM type (results/more-layouts), its seeds 1-3 (results/seed-spread) and W2 (results/widen-e2),
# the baselines a demo-side lever on LIBERO-Spatial is compared with
def grasp_failures_summary():
    """results/grasp-failures/summary.py as a module (loaded by path: the results/*/summary.py files
    that use its trace_report() share its file name)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("grasp_failures_summary", "results/grasp-failures/summary.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


F1_RECIPE_GROUPS = {"45-49": range(45, 50), "25-29": range(25, 30)}


def f1_recipe_runs() -> dict:
    """label -> closed-loop JSONL paths of F1's recipe runs (paths relative to the repo root)."""
    ml, ss = pathlib.Path("results/more-layouts"), pathlib.Path("results/seed-spread")
    return {
        "F1 (F1's recipe, seed 0)": [ml / "F1-closed-loop-45-49.jsonl", ml / "F1-closed-loop-25-29.jsonl"],
        "F1s1 (F1's recipe, seed 1)": [ss / "F1s1-spatial-e2-demos-only-seed1-ema/closed-loop.jsonl"],
        **{f"F1s{s} (F1's recipe, seed {s})": sorted((ss / f"F1s{s}-spatial-e2-demos-only-seed{s}-ema").glob("closed-loop-*.jsonl"))
           for s in (2, 3)},
        "W2 (F1's recipe, E2 widened 2x)": [pathlib.Path("results/widen-e2/W2-spatial-e2-widened-x2-f1-recipe-ema/closed-loop.jsonl")],
    }


def demos_lines(summaries, run_step="run.sh step 1"):
    """Prints the expert's successes / attempts per task of each (label, demos.json path)."""
    print("# the demos: successes / attempts per task (wasd_sim.collect --summary-only)")
    for label, path in summaries:
        if not path.exists():
            print(f"  {label}: not collected yet ({run_step})")
            continue
        d = json.loads(path.read_text())
        per = " ".join(f"{t['successes']}/{t['attempts']}" for t in sorted(d["tasks"], key=lambda t: t["task_id"]))
        print(f"  {label}: {d['successes']}/{d['attempts']} ({100 * d['successes'] / d['attempts']:.1f} %); per task {per}")
    print()


def report(suite, new_unseen, old_unseen, seen_file, config=None, label="AR"):
    """The tallies of CONFIG (None: each file's one config) in the three runs, printed."""
    new, old, seen_run = (episodes(p, config) for p in (new_unseen, old_unseen, seen_file))
    seen = {k: r for k, r in seen_run.items() if k[1] < 5}
    repeat = {k: r for k, r in seen_run.items() if k[1] == 45}
    hashes = {r["model_hashes"]["target"] for run in (new, old, seen_run) for r in run.values()}
    print(f"# {suite} {label}: target files {'the same in every run' if len(hashes) == 1 else 'DIFFER: ' + str(sorted(hashes))}")
    unseen = {**old, **new}
    print(f"unseen 25-29 (this machine): {wins(new)}/{len(new)}; 45-49 (earlier run): {wins(old)}/{len(old)}; "
          f"p = {fisher_p(wins(new), len(new), wins(old), len(old)):.3f}")
    print(f"unseen pooled: {wins(unseen)}/{len(unseen)}")
    if seen:
        print(f"seen 0-4: {wins(seen)}/{len(seen)}; vs unseen pooled p = "
              f"{fisher_p(wins(seen), len(seen), wins(unseen), len(unseen)):.3f}")
    print("per task (0-9), unseen pooled: " + per_task(unseen))
    if seen:
        print("per task (0-9), seen 0-4:      " + per_task(seen))
    for name, run in (("unseen 25-29", new), ("seen 0-4", seen)):
        if run:
            print(decoding_line(name, list(run.values()), actions=False))
    if repeat:
        same = sum(old[k]["actions_sha256"] == r["actions_sha256"] for k, r in repeat.items() if k in old)
        print(f"init state 45 here vs the earlier run: identical executed actions in {same}/{len(repeat)} episodes; "
              f"successes {wins(repeat)} here, {sum(bool(old[k]['success']) for k in repeat if k in old)} there")


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    report(*sys.argv[1:])

"""How far does each kind of expert xyz noise push the hand off the expert's own path, and does the
expert still succeed? (results/ou-noise-probe, README.md there; run from the repository root with
.venv-sim/bin/python)

    probe.py --tasks 0-9 --init-states 0 [--setting NOISE:RHO ...] [--out probe.jsonl]
    probe.py --table probe.jsonl ...     # the table of earlier runs, nothing run
    probe.py --policy POLICY.toml ...    # the policy's closed loop instead of a noisy expert

For every task and init state: the noise-free expert first (the reference path: its end-effector
positions), then the expert under each SETTINGS noise (the collector's seed for that task and init
state, ``wasd_sim.collect``'s formula with --seed 0), no rendering; ``--setting`` replaces SETTINGS. Per run: success, steps,
restarts (failed grasps sent back to "above"), and the path deviation: for each end-effector
position, the distance to the nearest point of the reference path (not time-aligned, so going
slower or faster costs nothing), its maximum and mean, in cm; and the mean |executed - label| xyz
(the noise as executed, after the clip). One JSON line per run, then a table per setting.

With ``--policy`` the policy of that config drives the episode instead (the closed loop of
results/fitting-single-task/diagnostics.py, 220 steps; rendering on): the same deviation from the
noise-free expert's path, to compare with how far the demos' noise takes the hand (no push)."""
import argparse
import json
import sys

import numpy as np

from wasd_eval.run import parse_ids
from wasd_sim import env as E
from wasd_sim import experts as X

sys.path.insert(0, "results/fitting-single-task")
from diagnostics import closed_loop_steps  # noqa: E402

SETTINGS = [("iid 0.2 (the demos')", 0.2, 0.0), ("OU 0.2, rho 0.9", 0.2, 0.9), ("OU 0.4, rho 0.9", 0.4, 0.9)]


def run(env, init, noise, rho, seed):
    ex = X.WaypointExpert(env.suite, env.task.name, noise=noise, seed=seed, noise_rho=rho)
    eef, pushes, grip = [], [], []

    def on_step(prev_obs, a, r, done, info, obs):
        eef.append(np.asarray(obs["robot0_eef_pos"], dtype=float))
        pushes.append(np.abs(np.asarray(a[:3]) - ex.clean_action[:3]))
        grip.append(float(a[6]))

    res = X.run_episode(env, init, expert=ex, geometry=False, on_step=on_step)
    res["first_close"] = first_close(eef, grip)
    return res, np.array(eef), np.array(pushes), ex.restarts


def run_policy(env, init, cfg, pol):
    """The closed loop of POL from INIT (diagnostics.closed_loop_steps): (summary, eef path)."""
    eef, grip, done, t = [], [], False, 0
    for t, obs, a, done in closed_loop_steps(cfg, env.task_id, init, 220, env.suite, env, pol):
        eef.append(np.asarray(obs["robot0_eef_pos"], dtype=float))
        grip.append(float(a[6]))
    return {"success": bool(done), "steps": t + 1, "first_close": first_close(eef, grip)}, np.array(eef)


def first_close(eef, grip):
    """Where the hand was when the gripper was first commanded closed (a[6] > 0), or None."""
    k = next((i for i, g in enumerate(grip) if g > 0), None)
    return None if k is None else eef[k]


def deviation(path, ref):
    d = np.linalg.norm(path[:, None, :] - ref[None, :, :], axis=-1).min(axis=1)
    return 100 * float(d.max()), 100 * float(d.mean())


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--tasks", default="0-9")
    p.add_argument("--init-states", default="0")
    p.add_argument("--setting", action="append", default=None, metavar="NOISE:RHO",
                   help="a noise setting instead of SETTINGS (repeatable): rho 0 = independent draws")
    p.add_argument("--out", default=None, help="also write the JSON lines here")
    p.add_argument("--policy", default=None, metavar="POLICY.toml",
                   help="run this policy's closed loop instead of the noise settings")
    p.add_argument("--table", nargs="+", default=None, metavar="JSONL",
                   help="run nothing: print the table of these JSON-line files")
    a = p.parse_args(argv)
    if a.table:
        table([json.loads(line) for path in a.table for line in open(path) if line.strip()])
        return 0
    settings = SETTINGS
    if a.setting:
        settings = []
        for spec in a.setting:
            noise, rho = (float(x) for x in spec.split(":"))
            settings.append((f"OU {noise:g}, rho {rho:g}" if rho else f"iid {noise:g}", noise, rho))
    lines = []
    pol = None
    if a.policy:
        import wasd

        pol = wasd.Policy.from_config(a.policy)
        settings = [(f"policy {a.policy}", 0.0, 0.0)]
    for task in parse_ids(a.tasks):
        env = E.make_env(a.suite, task, render=pol is not None)
        for init in parse_ids(a.init_states):
            seed = task * 1000 + init  # wasd_sim.collect's episode seed with --seed 0
            ref_res, ref, _, _ = run(env, init, 0.0, 0.0, seed)
            for name, noise, rho in settings:
                if pol is not None:
                    (res, path), pushes, restarts = run_policy(env, init, a.policy, pol), None, 0
                else:
                    res, path, pushes, restarts = run(env, init, noise, rho, seed)
                dmax, dmean = deviation(path, ref)
                line = {"task": task, "init_state": init, "setting": name, "noise": noise, "noise_rho": rho,
                        "success": res["success"], "steps": res["steps"], "restarts": restarts,
                        "reference_success": ref_res["success"], "reference_steps": ref_res["steps"],
                        "path_dev_max_cm": round(dmax, 2), "path_dev_mean_cm": round(dmean, 2),
                        "push_mean": None if pushes is None else round(float(pushes.mean()), 4),
                        # distance between this run's and the reference's first close (cm)
                        "close_dist_cm": None if res["first_close"] is None or ref_res["first_close"] is None
                        else round(100 * float(np.linalg.norm(res["first_close"] - ref_res["first_close"])), 2)}
                lines.append(line)
                print(json.dumps(line), flush=True)
        env.close()
    if a.out:
        with open(a.out, "w") as f:
            f.writelines(json.dumps(line) + "\n" for line in lines)
    print()
    table(lines)
    return 0


def table(lines):
    """The Markdown table of JSON lines LINES, one row per setting in order of appearance: success,
    restarts, the per-episode path deviation (max and mean) as mean and median over episodes, the
    mean push; then the noise-free reference's successes."""
    print("| setting | runs | success | restarts | path deviation max (cm): mean / median | "
          "path deviation mean (cm): mean / median | mean abs push (action units) | "
          "first close vs the reference's (cm): median, runs that closed |")
    print("|---|---|---|---|---|---|---|---|")
    groups = []
    for name in dict.fromkeys(r["setting"] for r in lines):
        rs = [r for r in lines if r["setting"] == name]
        groups.append((name, rs))
        if name.startswith("policy"):  # and split by outcome: how far off do failures go?
            groups += [(f"{name}: {k}", [r for r in rs if r["success"] == ok])
                       for k, ok in (("successes", True), ("failures", False))]
    for name, rs in groups:
        if not rs:
            continue
        dmax = [r["path_dev_max_cm"] for r in rs]
        dmean = [r["path_dev_mean_cm"] for r in rs]
        pushes = [r["push_mean"] for r in rs if r["push_mean"] is not None]
        push = f"{np.mean(pushes):.3f}" if pushes else "–"
        closes = [r["close_dist_cm"] for r in rs if r.get("close_dist_cm") is not None]
        close = f"{np.median(closes):.2f}, {len(closes)}" if closes else "–"
        print(f"| {name} | {len(rs)} | {sum(r['success'] for r in rs)}/{len(rs)} | "
              f"{sum(r['restarts'] for r in rs)} | {np.mean(dmax):.2f} / {np.median(dmax):.2f} | "
              f"{np.mean(dmean):.2f} / {np.median(dmean):.2f} | {push} | {close} |")
    ref_ok = {(r["task"], r["init_state"]): r["reference_success"] for r in lines}
    print(f"\nnoise-free reference: {sum(ref_ok.values())}/{len(ref_ok)} successes")


if __name__ == "__main__":
    sys.exit(main())

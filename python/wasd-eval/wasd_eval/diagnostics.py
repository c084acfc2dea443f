"""Closed-loop and demonstration diagnostics (run with .venv-sim/bin/python, repository root):

    python -m wasd_eval.diagnostics grasps DEMO.hdf5            # per demo: grasp offset from the start pose, close/lift steps, eef z at close
    python -m wasd_eval.diagnostics trace POLICY.toml TASK INIT  # closed loop: action, eef, finger aperture per step (first 120 steps)
    python -m wasd_eval.diagnostics which-object POLICY.toml TASK INIT ...  # closed loop: closest approach to every object
    python -m wasd_eval.diagnostics same A.hdf5 B.hdf5           # are two collections bit-identical (actions, states, frames)?
    python -m wasd_eval.diagnostics dagger DAGGER.hdf5           # per DAgger rollout: labeler phase runs, the longest "lift" phase
                                                # (object held, label z = +1) and the policy's mean z action in it
    python -m wasd_eval.diagnostics stalls DIR_OR_HDF5 ...      # per task, over DAgger rollouts (the driving policy's executed actions):
                                                # failed rollouts whose policy stands still (|xyz| < 0.05) for >= 30
                                                # steps, split by what the labeler says there (held: lift/carry/...)
    python -m wasd_eval.diagnostics chatter DIR_OR_HDF5_OR_JSONL ...  # per argument: full-scale z reversals and gripper flips per
                                                # step, of the executed actions and the labels (HDF5) or of the
                                                # policy's own commands (JSONL: policy_z_reversals/_gripper_flips)
    python -m wasd_eval.diagnostics closed-loop RUN.jsonl ...    # successes, min finger-bowl distance range and contacts per init-state group
    python -m wasd_eval.diagnostics per-task RUN.jsonl ...       # the same per task
    python -m wasd_eval.diagnostics metrics RUN_DIR ...          # held-out / training-frame TF and FR metrics from RUN_DIR/training_log.json
    python -m wasd_eval.diagnostics stage-ms RUN.jsonl ...       # per config: steps, rounds / skipped rounds / drafter passes per
                                                # action, then ms per action by policy stage (stage_us_sum / steps)
    python -m wasd_eval.diagnostics decoding RUN.jsonl LABEL     # one line: success, steps, actions, accepted length, target passes
                                                # and skipped rounds per action, round modes summed over the episodes
    python -m wasd_eval.diagnostics side-by-side LABEL=RUN.jsonl ...  # the same line per run, on the episodes every run has, after
                                                # the count of identical executed actions of the first two runs
    python -m wasd_eval.diagnostics fisher A.jsonl B.jsonl [LO-HI]  # successes of two closed-loop runs (init states LO-HI only)
                                                # and Fisher's exact test, two-sided
    python -m wasd_eval.diagnostics compare OLD.jsonl NEW.jsonl ...  # one config's two runs, episode by episode: changed outcomes
                                                # and action streams
    python -m wasd_eval.diagnostics tilt DIR_OR_HDF5_OR_JSONL ...  # per task: how far the gripper's approach axis tilts away from
                                                # the episode's first frame (demos or DAgger rollouts: obs/ee_ori;
                                                # closed-loop runs: max_gripper_tilt_deg)
    python -m wasd_eval.diagnostics start-tilt DIR_OR_HDF5 ...   # first frame's approach axis vs straight down, degrees
    python -m wasd_eval.diagnostics labeler-on-demos DEMO.hdf5 [N]  # the DAgger labeler (WaypointExpert(labeler=True)) on the
                                                # first N demos' own states (default 3): where its labels
                                                # differ from the demo's expert_actions (method check: the
                                                # collection expert replayed the same way reproduces them)
    python -m wasd_eval.diagnostics clip TARGET_DIR DIR_OR_HDF5 ...  # share of the training labels (expert_actions, else actions)
                                                # outside the target's q01/q99 per dimension: what a warm start
                                                # from TARGET_DIR (--norm-stats init) clips to the end bins
"""
import collections
import json
import itertools
import math
import sys

import numpy as np


def grasps(path):
    import h5py

    with h5py.File(path, "r") as f:
        d = f["data"]
        for k in sorted(d.keys(), key=lambda k: int(k.split("_")[1])):
            g = d[k]
            ea, ee, fing = g["expert_actions"][()], g["obs/ee_pos"][()], g["obs/gripper_states"][()]
            tc = int(np.argmax(ea[:, 6] > 0))  # first close command
            tl = tc + int(np.argmax(ea[tc:, 2] > 0.9))  # first full-speed lift after it
            print(f"{k:8s} T={len(ea):3d} grasp dxy {np.round(ee[tc, :2] - ee[0, :2], 3)} close@{tc} lift@{tl} "
                  f"eef z at close {ee[tc, 2]:.3f} fingers closed by step {tc + int(np.argmax(fing[tc:, 0] < 0.008))}")


def closed_loop_steps(cfg, task, init, steps, suite="libero_spatial", env=None, pol=None):
    """One closed-loop episode of the policy of ``cfg``: yields ``(t, obs, env_action, done)`` per
    step (``obs`` is the observation the action was computed from). Pass ``env``/``pol`` to reuse
    them across episodes."""
    import wasd
    from wasd_eval.run import libero_action, proprio_kwargs
    from wasd_sim import env as E

    env = E.make_env(suite, int(task)) if env is None else env
    pol = wasd.Policy.from_config(cfg) if pol is None else pol
    obs = env.reset_to_init_state(int(init))
    pol.reset()
    for t in range(steps):
        a, _ = pol.act(env.image(obs), env.instruction, step=t,
                       **proprio_kwargs(pol, lambda: obs["robot0_gripper_qpos"]))  # a proprio target's state
        a = libero_action(a)
        nxt, _, done, _ = env.step(a)
        yield t, obs, a, done
        if done:
            return
        obs = nxt


def trace(cfg, task, init):
    import wasd
    from wasd_sim import env as E

    env = E.make_env("libero_spatial", int(task))
    obj = env.obj_of_interest[0]
    for t, obs, a, done in closed_loop_steps(cfg, task, init, 120, env=env, pol=wasd.Policy.from_config(cfg)):
        print(f"t={t:3d} a_xyz={np.round(a[:3], 2)} g={a[6]:+.0f} eef={np.round(obs['robot0_eef_pos'], 3)} "
              f"fingers={np.round(obs['robot0_gripper_qpos'], 3)} {obj}={np.round(obs[obj + '_pos'], 3)}")
        if done:
            print("success at step", t + 1)


def which_object(cfg, task, *inits, suite="libero_spatial", steps=220):
    """Closed loop: which object does the gripper go to? Per episode, the closest approach of the
    end effector to every object in the scene (3-D, cm), nearest first, and the task's object."""
    import wasd
    from wasd_sim import env as E

    env = E.make_env(suite, int(task))
    pol = wasd.Policy.from_config(cfg)
    for init in inits:
        best, done, t = {}, False, 0
        for t, obs, _, done in closed_loop_steps(cfg, task, init, steps, suite, env, pol):
            for n in (k[:-4] for k in obs if k.endswith("_pos") and not k.startswith("robot") and "_to_" not in k):
                best[n] = min(best.get(n, np.inf), float(np.linalg.norm(obs["robot0_eef_pos"] - obs[n + "_pos"])))
        near = ", ".join(f"{n} {100 * d:.1f}" for n, d in sorted(best.items(), key=lambda x: x[1])[:4])
        print(f"task {task} init {init}: task object {env.obj_of_interest[0]}; closest approach (cm): {near}; "
              f"{'success' if done else 'failure'} at step {t + 1}")


def same(a, b):
    import h5py

    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        da, db = fa["data"], fb["data"]
        ok = sorted(da.keys()) == sorted(db.keys())
        for k in sorted(set(da.keys()) & set(db.keys())):
            for ds in ("actions", "expert_actions", "states", "obs/agentview_rgb"):
                eq = np.array_equal(da[k][ds][()], db[k][ds][()])
                ok &= eq
                print(k, ds, "identical" if eq else "DIFFERENT")
    print("bit-identical" if ok else "different")


def dagger(path):
    import h5py

    with h5py.File(path, "r") as f:
        d = f["data"]
        n_long = n_lift = n_steps = 0
        for k in sorted((k for k in d if k.startswith("demo_")), key=lambda k: int(k.split("_")[1])):
            g = d[k]
            ph = np.array([x.decode() for x in g["expert_phase"][()]])
            runs = [(p, len(list(it))) for p, it in itertools.groupby(ph)]
            longest = max([n for p, n in runs if p == "lift"], default=0)
            lift = ph == "lift"
            z = float(g["actions"][lift, 2].mean()) if lift.any() else float("nan")
            n_long += longest >= 40
            n_lift += int(lift.sum())
            n_steps += len(ph)
            print(f"{k:8s} init {int(g.attrs['init_state_idx']):2d} {'success' if g.attrs['success'] else 'fail   '} "
                  f"restarts {int(g.attrs['expert_restarts'])} longest lift {longest:3d} steps, policy mean z in lift {z:+.2f} | "
                  + " ".join(f"{p}:{n}" for p, n in runs))
        print(f"rollouts with a lift phase of >= 40 steps: {n_long}; lift-phase steps {n_lift} of {n_steps} frames")


STILL_XYZ, STALL_STEPS = 0.05, 30


def stall_runs(actions, phases):
    """(start, length, majority labeler phase) of every run of >= STALL_STEPS consecutive steps whose
    executed xyz action stays below STILL_XYZ in every axis (the policy standing still)."""
    still = np.abs(np.asarray(actions)[:, :3]).max(axis=1) < STILL_XYZ
    out, t = [], 0
    for s, it in itertools.groupby(still):
        n = len(list(it))
        if s and n >= STALL_STEPS:
            ph, cnt = np.unique(phases[t:t + n], return_counts=True)
            out.append((t, n, str(ph[np.argmax(cnt)])))
        t += n
    return out


def stalls(*paths):
    """Per DAgger file (one task): how many failed rollouts end up standing still, and in which of
    the labeler's phases: "held" (backout/lift/carry/lower: the object is in the fingers, the label
    says move it) against the approach and grasp phases. A policy with no proprioception sees
    nearly the same frame while it closes and when it should start lifting, so a closed-loop fixed
    point at the grasp shows here as a long "lift" stall with the label z at +1."""
    import h5py
    from wasd_sim.experts import WaypointExpert

    tot = {"rollouts": 0, "fail": 0, "stall": 0, "held": 0, "steps_held": 0, "frames": 0}
    for path in hdf5_files(paths):
        with h5py.File(path, "r") as f:
            d = f["data"]
            per = {"rollouts": 0, "fail": 0, "stall": 0, "held": 0, "steps_held": 0, "frames": 0}
            where = []
            for k in sorted((k for k in d if k.startswith("demo_")), key=lambda k: int(k.split("_")[1])):
                g = d[k]
                ph = np.array([x.decode() for x in g["expert_phase"][()]])
                runs = stall_runs(g["actions"][()], ph)
                per["rollouts"] += 1
                per["frames"] += len(ph)
                if g.attrs["success"]:
                    continue
                per["fail"] += 1
                per["stall"] += bool(runs)
                held = [r for r in runs if r[2] in WaypointExpert.POST_GRASP]
                per["held"] += bool(held)
                per["steps_held"] += sum(n for _, n, _ in held)
                where += [f"init {int(g.attrs['init_state_idx'])}: {n} steps from {t} ({p})" for t, n, p in runs]
            name = str(d.attrs.get("task_name", path.split("/")[-1]))[:60]
            print(f"{name}: {per['fail']}/{per['rollouts']} failed; standing still >= {STALL_STEPS} steps in "
                  f"{per['stall']}, of which with the object held (labeler in a post-grasp phase) {per['held']} "
                  f"({per['steps_held']} of {per['frames']} frames)")
            for w in where:
                print(f"    {w}")
            for k2 in tot:
                tot[k2] += per[k2]
    print(f"all: {tot['fail']}/{tot['rollouts']} failed; standing still in {tot['stall']}, with the object held in "
          f"{tot['held']} ({tot['steps_held']} of {tot['frames']} frames)")


def chatter(*paths):
    """Per argument: how often the commands reverse z at full scale and switch the gripper, per
    step (and per 100 steps). HDF5 demos / DAgger rollouts: the executed ``actions`` and the labels
    ``expert_actions``; closed-loop JSONL: the policy's own commands as the evaluator counted them."""
    import h5py
    from wasd_eval.run import chatter_counts

    for arg in paths:
        if arg.endswith(".jsonl"):
            rs = rows([arg])
            if not all("policy_z_reversals" in r for r in rs):
                print(f"{arg}: no chatter counts (run before wasd_eval.run recorded them)")
                continue
            n = sum(max(r["steps"] - 1, 0) for r in rs)
            zr, gf = sum(r["policy_z_reversals"] for r in rs), sum(r["policy_gripper_flips"] for r in rs)
            print(f"{arg}: {len(rs)} episodes, {n} transitions | policy z reversals {zr / n:.3f}/step, "
                  f"gripper flips {gf / n:.3f}/step ({100 * gf / n:.1f} per 100 steps)")
            continue
        tot = {"actions": [0, 0, 0], "expert_actions": [0, 0, 0]}
        for path in hdf5_files([arg]):
            with h5py.File(path, "r") as f:
                for k in f["data"]:
                    if not k.startswith("demo_"):
                        continue
                    for key in tot:
                        if key in f["data"][k]:
                            for i, c in enumerate(chatter_counts(f["data"][k][key][()])):
                                tot[key][i] += c
        parts = [f"{'executed' if key == 'actions' else 'labels'}: z reversals {zr / n:.3f}/step, gripper flips "
                 f"{gf / n:.3f}/step ({100 * gf / n:.1f} per 100 steps)" for key, (zr, gf, n) in tot.items() if n]
        print(f"{arg}: " + " | ".join(parts))


GROUPS = {"0-4": range(0, 5), "5-24": range(5, 25), "25-44": range(25, 45), "45-49": range(45, 50)}


def rows(paths):
    """wasd_eval.run JSONL files -> one dict per episode."""
    return [json.loads(line) for p in paths for line in open(p) if line.strip()]


def closed_loop(*paths):
    rs = rows(paths)
    for name, ids in GROUPS.items():
        xs = [r for r in rs if r["episode"] in ids]
        if xs:
            d = [r["min_finger_object_m"] * 1000 for r in xs]
            print(f"init {name}: {sum(r['success'] for r in xs)}/{len(xs)} successes, min finger-bowl "
                  f"{min(d):.1f} ... {max(d):.1f} mm, contact (<= 0) in {sum(x <= 0 for x in d)}")
    print(f"all: {sum(r['success'] for r in rs)}/{len(rs)}; steps of the successes {[r['steps'] for r in rs if r['success']]}")


def per_task(*paths):
    """Closed-loop JSONL (any tasks) -> one line per task: successes, contact, min finger-object."""
    rs = rows(paths)
    for t in sorted({r["task"] for r in rs}):
        xs = [r for r in rs if r["task"] == t]
        d = [r["min_finger_object_m"] * 1000 for r in xs]
        ok = [r["steps"] for r in xs if r["success"]]
        print(f"task {t} ({xs[0]['task_name'][:60]}): {len(ok)}/{len(xs)} successes (steps {ok}), contact (<= 0) "
              f"in {sum(x <= 0 for x in d)}, min finger-object {min(d):.1f} ... {max(d):.1f} mm")
    print(f"all: {sum(r['success'] for r in rs)}/{len(rs)}, contact in "
          f"{sum(r['min_finger_object_m'] <= 0 for r in rs)}, errors {sum(bool(r.get('error')) for r in rs)}")


def metrics(*dirs):
    def f(m):
        return f"{m['mean_abs_bin_err']:.1f} ({m['per_dim']['xyz_mean_abs_bin_err']:.1f}) / {m['per_dim']['gripper_agreement']:.3f}"

    for run in dirs:
        t = json.load(open(f"{run}/training_log.json"))
        h, tr = t["heldout"], t["train_eval"]
        print(f"{run}: {t['steps']} steps | held-out ({h['frames']} frames) TF {f(h)} | FR {f(h['free_running'])} | "
              f"train frames gripper TF {tr['per_dim']['gripper_agreement']:.2f} -> FR "
              f"{tr['free_running']['per_dim']['gripper_agreement']:.2f}")


def stage_ms(*paths):
    """Closed-loop JSONL -> per config: rounds, verify-skipped rounds and drafter passes per action, and
    the Rust policy's wall time per action by stage (the sum of stage_us_sum over every step / steps)."""
    by = {}
    for r in rows(paths):
        by.setdefault(r["config"], []).append(r)
    print("# config: steps, rounds per action, skipped (verify-skip) rounds per action, drafter passes per action;")
    print("# then ms per action by stage (sum of stage_us_sum over all steps / steps), largest first")
    for c, rs in by.items():
        steps = sum(r["steps"] for r in rs)
        st = {}
        for r in rs:
            for k, v in (r.get("stage_us_sum") or {}).items():
                st[k] = st.get(k, 0) + v
        print(f"{c}: steps {steps}, rounds {sum(r.get('rounds') or 0 for r in rs) / steps:.3f}, "
              f"skipped {sum(r.get('skipped_rounds') or 0 for r in rs) / steps:.3f}, "
              f"drafter passes {sum((r.get('drafter_passes_per_action') or 0) * r['steps'] for r in rs) / steps:.2f}")
        print("   " + ", ".join(f"{k} {v / steps / 1000:.2f}" for k, v in sorted(st.items(), key=lambda kv: -kv[1]) if v))


def decoding_line(name, rs, actions=True):
    """Totals of closed-loop episodes ``rs`` as one line: success, steps, [actions,] accepted length
    (1 + accepted tokens / rounds), target passes per action, skipped rounds, round modes summed."""
    tot = lambda k: sum(r.get(k) or 0 for r in rs)  # noqa: E731
    modes = collections.Counter()
    for r in rs:
        modes.update(r.get("round_modes") or {})
    return (f"{name}: success {tot('success')}/{len(rs)}, steps {tot('steps')}, "
            + (f"actions {tot('actions')}, " if actions else "")
            + f"accepted length {1 + tot('accepted_tokens') / tot('rounds'):.3f}, "
            f"target passes per action {tot('target_passes') / tot('actions'):.3f}, "
            f"skipped rounds {tot('skipped_rounds')}, modes {dict(sorted(modes.items())) or '-'}")


def decoding(path, label):
    print(decoding_line(label, rows([path])))


def side_by_side(*named):
    """LABEL=RUN.jsonl pairs -> the decoding line of each run over the episodes (task, init state)
    that every run has; first the count of identical executed actions between the first two."""
    names = [n.rsplit("=", 1)[0] for n in named]  # a label may hold "=", a path rarely
    runs = [{(r["task"], r["episode"]): r for r in rows([n.rsplit("=", 1)[1]])} for n in named]
    keys = sorted(set.intersection(*(set(r) for r in runs)))
    print("# the episodes (task, init state) every run has; accepted length = 1 + accepted tokens / rounds;")
    print("# round modes summed over the episodes ('-': the rows predate the round_modes field)")
    print(f"episodes {len(keys)}; identical executed actions, first vs second run: "
          f"{sum(runs[0][k]['actions_sha256'] == runs[1][k]['actions_sha256'] for k in keys)}")
    for name, run in zip(names, runs):
        print(decoding_line(name, [run[k] for k in keys], actions=False))


def fisher_p(a: int, n: int, b: int, m: int) -> float:
    """Two-sided Fisher's exact test for a/n vs b/m successes: the probability, with the margins
    fixed, of a table no more likely than the observed one (the usual "sum of smaller p" rule)."""
    k, tot = a + b, n + m

    def pr(x):
        return math.comb(n, x) * math.comb(m, k - x) / math.comb(tot, k)

    obs = pr(a)
    return min(1.0, sum(pr(x) for x in range(max(0, k - m), min(k, n) + 1) if pr(x) <= obs * (1 + 1e-9)))


def fisher(path_a, path_b, episodes=None):
    lo, hi = (int(x) for x in episodes.split("-")) if episodes else (-1, 1 << 30)
    (a, n), (b, m) = ((sum(bool(r["success"]) for r in rs), len(rs)) for rs in
                      ([r for r in rows([p]) if lo <= r["episode"] <= hi] for p in (path_a, path_b)))
    print(f"{path_a}: {a}/{n} | {path_b}: {b}/{m} | Fisher exact two-sided p = {fisher_p(a, n, b, m):.3f}")


def compare(old, *new):
    """Two closed-loop runs of one config, episode by episode: the episodes whose success or action
    stream (``actions_sha256``) differ between OLD and NEW (NEW may be several shard files), then totals."""
    key = lambda r: (r["task"], r["episode"])  # noqa: E731
    was = {key(r): r for r in rows([old])}
    now = {key(r): r for r in rows(new)}
    same = 0
    for k, r in sorted(now.items()):
        o = was[k]
        eq = o["actions_sha256"] == r["actions_sha256"]
        same += eq
        if o["success"] != r["success"] or not eq:
            print(k, "old", o["success"], o["steps"], "new", r["success"], r["steps"],
                  "same actions" if eq else "actions differ")
    print(f"{len(now)} episodes: identical actions {same}, different {len(now) - same}; successes old "
          f"{sum(was[k]['success'] for k in now)} new {sum(r['success'] for r in now.values())}")


def hdf5_files(paths):
    import glob
    import os

    out = []
    for p in paths:
        out += sorted(glob.glob(os.path.join(p, "**", "*.hdf5"), recursive=True)) if os.path.isdir(p) else [p]
    return out


def clip(target_dir, *paths):
    """Per file and in all: the fraction of label values outside the q01/q99 in TARGET_DIR's
    manifest, per action dimension (wasd_train.pipeline.clip_fractions; run with .venv-train)."""
    import os

    import h5py
    from wasd_train.pipeline import clip_fractions
    from wasd_train.warm_start import manifest_norm_stats

    key, st = manifest_norm_stats(target_dir)
    print(f"norm_stats[{key}] of {target_dir}: q01 {np.round(st['q01'], 3).tolist()} q99 {np.round(st['q99'], 3).tolist()}")
    labels = []
    for path in hdf5_files(paths):
        with h5py.File(path, "r") as f:
            g = f["data"]
            a = np.concatenate([g[k]["expert_actions" if "expert_actions" in g[k] else "actions"][()] for k in g])
        labels.append(a)
        print(f"{os.path.basename(path)[:60]:60s} frames {len(a):6d}  clipped per dim {np.round(clip_fractions(a, st), 3).tolist()}")
    a = np.concatenate(labels)
    print(f"{'all files':60s} frames {len(a):6d}  clipped per dim {np.round(clip_fractions(a, st), 3).tolist()}")


def tilt(*paths):
    """Per task file (demos or DAgger rollouts, anything with ``obs/ee_ori`` quaternions, robosuite's
    x, y, z, w order): the largest tilt of the gripper's approach axis (its z axis) away from its
    direction in the episode's first frame, in degrees, so a turn about that axis (the 90-degree yaw
    some Object tasks' experts make) does not count, as p10 / p50 / p90 over the episodes, for all
    episodes and for the successful and failed ones (``success`` attribute; demos have none and
    count as successes); then the same over each argument's files."""
    import os

    import h5py
    from wasd_sim.geometry import approach_axis, tilt_deg

    pct = lambda v: "-" if not len(v) else "/".join(f"{x:5.1f}" for x in np.percentile(v, [10, 50, 90]))  # noqa: E731
    line = lambda name, by: (f"{name[:60]:60s} n={len(by[True]) + len(by[False]):3d}  all {pct(by[True] + by[False])}  "  # noqa: E731
                             f"succeeded {pct(by[True])}  failed {pct(by[False])}")
    totals = []
    for arg in paths:
        group = {True: [], False: []}
        if arg.endswith(".jsonl"):  # a closed-loop run (wasd_eval.run records max_gripper_tilt_deg)
            by_task = {}
            for r in rows([arg]):
                if r.get("max_gripper_tilt_deg") is not None:
                    by_task.setdefault(r["task"], {True: [], False: []})[bool(r["success"])].append(r["max_gripper_tilt_deg"])
            for t, by in sorted(by_task.items()):
                for ok in by:
                    group[ok] += by[ok]
                print(line(f"{arg} task {t}", by))
            totals.append(line(f"all of {arg}", group))
            continue
        for path in hdf5_files([arg]):
            by = {True: [], False: []}
            with h5py.File(path, "r") as f:
                for k in f["data"]:
                    g = f["data"][k]
                    q = g["obs/ee_ori"][()]
                    deg = tilt_deg(approach_axis(q[0]), q)
                    by[bool(g.attrs.get("success", True))].append(float(deg.max()))
            for ok in by:
                group[ok] += by[ok]
            print(line(os.path.basename(path).removesuffix(".hdf5"), by))
        totals.append(line(f"all of {arg}", group))
    print("# per argument (max approach-axis tilt from frame 0, degrees, p10/p50/p90):")
    print("\n".join(totals))


def start_tilt(*paths):
    """Per argument (demo or rollout HDF5 files / folders): the angle between the first frame's
    approach axis and straight down (``wasd_sim.geometry.DOWN``), degrees, min / p50 / max over the
    episodes: how far LIBERO's start poses are from the straight-down hold's target."""
    import h5py
    from wasd_sim.geometry import DOWN, approach_axis

    for arg in paths:
        degs = []
        for path in hdf5_files([arg]):
            with h5py.File(path, "r") as f:
                for k in f["data"]:
                    z = approach_axis(f["data"][k]["obs/ee_ori"][0])
                    degs.append(float(np.degrees(np.arccos(np.clip(z @ DOWN, -1.0, 1.0)))))
        print(f"{arg}: n={len(degs)} start angle to straight down min/p50/max "
              f"{min(degs):.2f} / {np.median(degs):.2f} / {max(degs):.2f} degrees")


def labeler_on_demos(path, n="3"):
    """Replays each demo's MuJoCo states (``states``, before every action) into a fresh env at its
    init state and asks two experts for a label at every state: the collection expert
    (``labeler=False``, which made ``expert_actions``: a method check, it should reproduce them)
    and the DAgger labeler (``labeler=True``). Per demo and overall: the mean |label difference|
    per dimension against the demo's labels, the share of frames whose xyz label differs by more
    than 0.1 (in the [-1, 1] env action) or whose gripper label differs, and the labeler's phase
    at the frames that differ. Labels the two experts give one state differently are labels that
    teach a policy two things there."""
    import collections

    import h5py
    from wasd_sim import experts as X
    from wasd_sim.env import make_env

    with h5py.File(path, "r") as f:
        d = f["data"]
        suite, task_id = str(d.attrs["suite"]), int(d.attrs["task_id"])  # wasd_sim.collect's file attrs
        names = sorted((k for k in d if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))[: int(n)]
        demos = [(k, int(d[k].attrs["init_state_idx"]), d[k]["states"][()], d[k]["obs/gripper_states"][()],
                  d[k]["expert_actions"][()]) for k in names]
    env = make_env(suite, task_id, resolution=128, seed=0)
    task_name = env.task.name
    tot = {m: collections.Counter() for m in ("collector", "labeler")}
    diffs = {m: [] for m in tot}
    phases_at_diff = collections.Counter()
    try:
        for k, init, states, grip, labels in demos:
            env.reset_to_init_state(init)
            ex = {"collector": X.WaypointExpert(suite, task_name), "labeler": X.WaypointExpert(suite, task_name, labeler=True)}
            for m in ex:
                ex[m].reset(env)
            out = {m: [] for m in ex}
            ph = []
            for t in range(len(labels)):
                env.sim.set_state_from_flattened(states[t])
                env.sim.forward()
                obs = {"robot0_gripper_qpos": grip[t]}
                for m, e in ex.items():
                    e.act(env, obs)
                    out[m].append(e.clean_action.copy())
                ph.append(ex["labeler"].phase.name)
            line = []
            for m in ex:
                a = np.asarray(out[m])
                dif = np.abs(a - labels)
                xyz_bad = dif[:, :3].max(1) > 0.1
                grip_bad = np.sign(a[:, 6]) != np.sign(labels[:, 6])
                tot[m].update(frames=len(a), xyz=int(xyz_bad.sum()), grip=int(grip_bad.sum()))
                diffs[m].append(dif)
                if m == "labeler":
                    phases_at_diff.update(p for p, b in zip(ph, xyz_bad | grip_bad) if b)
                line.append(f"{m}: xyz>0.1 {xyz_bad.mean():.3f} gripper {grip_bad.mean():.3f}")
            print(f"{k:8s} init {init:2d} frames {len(labels):3d} | " + " | ".join(line))
    finally:
        env.close()
    for m in tot:
        dif = np.concatenate(diffs[m])
        print(f"all {m}: frames {tot[m]['frames']}, xyz label off by > 0.1 in {tot[m]['xyz'] / tot[m]['frames']:.3f}, "
              f"gripper label differs in {tot[m]['grip'] / tot[m]['frames']:.3f}, mean |diff| per dim "
              + "[" + ", ".join(f"{x:.3f}" for x in dif.mean(0)) + "]")
    print("labeler phase at the frames that differ: " + ", ".join(f"{p} {c}" for p, c in phases_at_diff.most_common()))


COMMANDS = {
    "grasps": grasps, "trace": trace, "same": same, "dagger": dagger, "closed-loop": closed_loop,
    "per-task": per_task, "which-object": which_object, "stalls": stalls, "chatter": chatter,
    "metrics": metrics, "stage-ms": stage_ms, "decoding": decoding, "side-by-side": side_by_side,
    "fisher": fisher, "compare": compare, "tilt": tilt, "start-tilt": start_tilt,
    "clip": clip, "labeler-on-demos": labeler_on_demos,
}


def main(argv):
    """Dispatch `COMMAND ARGS...`; with no command, `-h` / `--help` or an unknown one: the usage."""
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(__doc__)
        if argv and argv[0] not in ("-h", "--help"):
            print(f"unknown command {argv[0]!r}; one of: {', '.join(COMMANDS)}", file=sys.stderr)
            return 2
        return 0 if argv else 2
    COMMANDS[argv[0]](*argv[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

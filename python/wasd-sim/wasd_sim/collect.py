"""Collect scripted-expert demonstrations into HDF5 files in LIBERO's layout.

One file per task, ``<out>/<suite>/<task_name>_demo.hdf5``:

    data/                          attrs: suite, task_id, task_name, instruction (= language),
                                          problem_info (json), bddl_file_content, env_name,
                                          image_size, render_size, image_rotated_180, fps, ...
    data/demo_<n>/                 attrs: num_samples, init_state_idx, seed, noise, [noise_rho,]
                                          rot_noise, rot_noise_rho, [grip_noise, grip_release,
                                          grip_window, grip_releases,]
                                          success, attempt, complete
        actions            (T, 7)  float32  executed actions (with the expert's noise, if any)
        expert_actions     (T, 7)  float32  the expert's noise-free actions from the same states
                                            (DART-style labels for behaviour cloning)
        obs/agentview_rgb  (T, S, S, 3) uint8   (rotated 180 deg, OpenVLA's convention)
        obs/ee_pos         (T, 3), obs/ee_ori (T, 4 quat xyzw), obs/gripper_states (T, 2),
        obs/joint_states   (T, 7)
        final_obs/agentview_rgb (1, S, S, 3)    frame after the last action (default), or
        next_obs/agentview_rgb (T, S, S, 3)     frame after each action (--next full);
                                               next_frames(demo) gives (T, S, S, 3) either way
        robot_states       (T, 9)  gripper qpos (2) + eef pos (3) + eef quat (4)
        states             (T, n)  flattened MuJoCo state before each action
        rewards (T,), dones (T,)   dones[-1] = 1
        geometry/finger_object, finger_receptacle, object_receptacle (T,) float32 (metres)

Resumable: demos already complete are kept and their init states skipped; attempts (including
failures) are logged in ``data.attrs["attempts_json"]``. Only successful episodes are stored.
Init states are tried in order from ``--init-states``; where the expert fails the collection
moves on to the next, and with ``--retries N`` it comes back, after the pass, to the init states
still without a demo (another noise draw each time), so demos can stay within, e.g., 0-19.

    python -m wasd_sim.collect --suite libero_object --tasks 0-9 --episodes 5 --out data/libero
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

from . import env as E
from . import expert_episodes as XE
from . import experts as X


def task_file(out_dir: str, suite: str, task_name: str) -> str:
    return os.path.join(out_dir, suite, f"{task_name}_demo.hdf5")


def load_state(f):
    """(the ``data`` group, the attempts log, the init states that already have a demo), after
    dropping demos whose write was interrupted (no ``complete`` attribute)."""
    data = f.require_group("data")
    # drop incomplete demos (interrupted writes)
    for k in list(data.keys()):
        if k.startswith("demo_") and not data[k].attrs.get("complete", False):
            del data[k]
    attempts = json.loads(data.attrs.get("attempts_json", "[]"))
    done_init = {int(data[k].attrs["init_state_idx"]) for k in data.keys() if k.startswith("demo_")}
    return data, attempts, done_init


def next_demo_name(data) -> str:
    """``demo_<max index + 1>`` (LIBERO's naming)."""
    return f"demo_{max([int(k.split('_')[1]) for k in data.keys() if k.startswith('demo_')], default=-1) + 1}"


def next_frames(demo) -> np.ndarray:
    """Frames after each action, (T, S, S, 3): ``next_obs/agentview_rgb`` when stored, else
    ``obs/agentview_rgb[1:]`` followed by ``final_obs/agentview_rgb``."""
    if "next_obs" in demo:
        return demo["next_obs/agentview_rgb"][()]
    return np.concatenate([demo["obs/agentview_rgb"][1:], demo["final_obs/agentview_rgb"][()]], 0)


def write_demo(data, name: str, rec: dict, meta: dict, compression, store_next="final", extra: dict | None = None):
    """One demo group from ``new_record``/``record_step`` lists; ``extra`` datasets beside them;
    ``complete`` is set last, so an interrupted write is dropped by ``load_state``."""
    g = data.create_group(name)
    kw = dict(compression=compression) if compression else {}
    T = len(rec["actions"])
    g.create_dataset("actions", data=np.asarray(rec["actions"], np.float32))
    g.create_dataset("expert_actions", data=np.asarray(rec["expert_actions"], np.float32))
    o = g.create_group("obs")
    img = np.stack(rec["agentview_rgb"]).astype(np.uint8)
    o.create_dataset("agentview_rgb", data=img, chunks=(1,) + img.shape[1:], **kw)
    for k in ("ee_pos", "ee_ori", "gripper_states", "joint_states"):
        o.create_dataset(k, data=np.asarray(rec[k], np.float32))
    nimg = np.stack(rec["next_agentview_rgb"]).astype(np.uint8)
    if store_next == "full":
        g.create_group("next_obs").create_dataset(
            "agentview_rgb", data=nimg, chunks=(1,) + nimg.shape[1:], **kw)
    else:  # the frame after the last action only; next_frames() rebuilds the full sequence
        g.create_group("final_obs").create_dataset("agentview_rgb", data=nimg[-1:], **kw)
    g.create_dataset("robot_states", data=np.asarray(rec["robot_states"], np.float32))
    g.create_dataset("states", data=np.asarray(rec["states"], np.float64))
    g.create_dataset("rewards", data=np.asarray(rec["rewards"], np.float32))
    dones = np.zeros(T, np.uint8)
    dones[-1] = 1
    g.create_dataset("dones", data=dones)
    geo = g.create_group("geometry")
    for k, v in rec["geometry"].items():
        geo.create_dataset(k, data=np.asarray(v, np.float32))
    for k, v in (extra or {}).items():
        g.create_dataset(k, data=v)
    for k, v in meta.items():
        g.attrs[k] = v
    g.attrs["num_samples"] = T
    g.attrs["complete"] = True


def init_file_attrs(data, env, image_size: int, render_size: int, expert_variant: str, **extra):
    """The ``data`` group's attributes of a new file (LIBERO's layout plus what training reads)."""
    with open(env.bddl_file) as bf:
        data.attrs["bddl_file_content"] = bf.read()
    data.attrs.update({
        "suite": env.suite, "task_id": env.task_id, "task_name": env.task.name,
        "instruction": env.instruction, "language": env.instruction,
        "problem_info": json.dumps({"language_instruction": env.instruction,
                                    "problem_name": env.env.problem_name,
                                    "domain_name": env.env.domain_name}),
        "env_name": env.env.problem_name, "image_size": image_size, "render_size": render_size,
        "camera": E.CAMERA, "image_rotated_180": True, "fps": 20, "control": "OSC_POSE delta",
        "max_steps": env.max_steps, "num_steps_wait": env.num_steps_wait,
        "expert": "wasd_sim.experts.WaypointExpert", "expert_variant": expert_variant, **extra,
    })


RECORD_KEYS = ("actions", "expert_actions", "agentview_rgb", "next_agentview_rgb", "ee_pos", "ee_ori",
               "gripper_states", "joint_states", "robot_states", "states", "rewards")


def new_record() -> dict:
    """Per-step lists that ``write_demo`` stores (``states`` is filled by the caller)."""
    return {k: [] for k in RECORD_KEYS}


def record_step(rec: dict, env, prev_obs, action, label, reward, obs, image_size: int, store_next: str = "final"):
    """Append one step: the executed ``action``, the expert's ``label`` for the state before it,
    the (rotated, resized) frame before and after, and the robot state before it."""
    rec["actions"].append(np.asarray(action, np.float32))
    rec["expert_actions"].append(np.asarray(label, np.float32))
    rec["agentview_rgb"].append(E.resize_image(env.image(prev_obs), image_size))
    if store_next == "full" or not rec["next_agentview_rgb"]:
        rec["next_agentview_rgb"].append(E.resize_image(env.image(obs), image_size))
    else:
        rec["next_agentview_rgb"][0] = E.resize_image(env.image(obs), image_size)
    rec["ee_pos"].append(prev_obs["robot0_eef_pos"])
    rec["ee_ori"].append(prev_obs["robot0_eef_quat"])
    rec["gripper_states"].append(prev_obs["robot0_gripper_qpos"])
    rec["joint_states"].append(prev_obs["robot0_joint_pos"])
    rec["robot_states"].append(np.concatenate([
        prev_obs["robot0_gripper_qpos"], prev_obs["robot0_eef_pos"], prev_obs["robot0_eef_quat"]]))
    rec["rewards"].append(float(reward))


def _candidates(pool: list[int], attempts: list[dict], have_demo: set[int], retries: int):
    """(init state, pass) pairs to attempt, in order: the first pass over ``pool`` (skipping init
    states attempted or with a demo already), then ``retries`` passes over the init states still
    without a demo (``have_demo`` is read as the collection goes); pairs already in ``attempts``
    (a resumed collection) are skipped."""
    done = {(a["init_state_idx"], a.get("retry", 0)) for a in attempts}
    tried = {a["init_state_idx"] for a in attempts}
    for retry in range(retries + 1):
        for idx in pool:
            if idx in have_demo or (idx, retry) in done or (retry == 0 and idx in tried):
                continue
            yield idx, retry


def collect_task(suite: str, task_id: int, episodes: int, out_dir: str, image_size: int = 128,
                 render_size: int = 256, noise: float = 0.0, seed: int = 0, max_attempts: int | None = None,
                 store_next: str = "final", compression: str | None = "gzip", drop_noops: bool = False,
                 init_states: range | None = None, progress=None, expert_variant: str = "default",
                 rot_noise: float = 0.0, rot_noise_rho: float = 0.9, noise_rho: float = 0.0,
                 grip_noise: float = 0.0, grip_release: tuple | None = None,
                 grip_window: tuple | None = None, retries: int = 0) -> dict:
    """Collect up to ``episodes`` successful demos of one task; returns a summary.

    ``init_states`` limits which of the suite's fixed init states are used (default all), so the
    others can be kept for evaluation (``wasd_eval.run --init-states``). After one pass over
    them, ``retries`` more passes try the init states still without a demo again, each attempt
    with another noise draw (its seed moves by 10**7 per pass), so that a failure does not push
    the demos onto init states outside ``init_states``."""
    import h5py

    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    env = E.make_env(suite, task_id, resolution=render_size, render=True)
    path = task_file(out_dir, suite, env.task.name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    max_attempts = max_attempts if max_attempts is not None else 2 * episodes
    summary = {"suite": suite, "task_id": task_id, "task_name": env.task.name, "file": path}
    with h5py.File(path, "a") as f:
        data, attempts, done_init = load_state(f)
        if "suite" in data.attrs and str(data.attrs.get("expert_variant", "default")) != expert_variant:
            raise ValueError(f"{path} holds demos of expert variant {data.attrs.get('expert_variant', 'default')!r}, "
                             f"not {expert_variant!r}: collect into another --out")
        if "suite" not in data.attrs:
            init_file_attrs(data, env, image_size, render_size, expert_variant)
        n_ok = len(done_init)
        n_try = len(attempts)
        if progress is not None:
            progress.update(min(n_ok, episodes))
        pool = [i for i in (init_states if init_states is not None else range(env.n_init_states))
                if 0 <= i < env.n_init_states]
        have_demo = set(done_init)
        for idx, retry in _candidates(pool, attempts, have_demo, retries):
            if n_ok >= episodes or n_try >= max_attempts:
                break
            ep_seed = seed * 100_000 + task_id * 1000 + idx + retry * 10_000_000
            rec = new_record()
            ex = X.expert_for(suite, env.task.name, noise=noise, seed=ep_seed, variant=expert_variant,
                                  rot_noise=rot_noise, rot_noise_rho=rot_noise_rho, noise_rho=noise_rho,
                                  grip_noise=grip_noise, grip_release=grip_release, grip_window=grip_window)

            def on_step(prev_obs, a, r, done, info, obs, _rec=rec):
                if drop_noops and np.linalg.norm(a[:6]) < 1e-4 and _rec["actions"] and \
                        _rec["actions"][-1][6] == a[6]:
                    _rec["states"].pop()
                    return
                record_step(_rec, env, prev_obs, a, ex.clean_action, r, obs, image_size, store_next)

            # states before each action: record via a wrapper around env.step
            states = rec["states"]
            orig_step = env.step

            def step_with_state(a, _orig=orig_step):
                states.append(env.sim.get_state().flatten())
                return _orig(a)

            env.step = step_with_state
            try:
                t0 = time.time()
                res = XE.run_episode(env, idx, expert=ex, geometry=True, on_step=on_step,
                                    keep_geometry=True)
            finally:
                env.step = orig_step
            n_try += 1
            att = {"init_state_idx": idx, "seed": ep_seed, "success": res["success"],
                   "steps": res["steps"], "seconds": round(time.time() - t0, 2)}
            if retry:  # absent means the first pass: earlier logs stay as they were
                att["retry"] = retry
            attempts.append(att)
            if res["success"]:
                rec["geometry"] = res["geometry_steps"]
                assert len(rec["states"]) == len(rec["actions"])
                attrs = {"init_state_idx": idx, "seed": ep_seed, "noise": noise, "rot_noise": rot_noise,
                         "rot_noise_rho": rot_noise_rho, "success": True,
                         "attempt": n_try - 1, "steps": res["steps"]}
                if noise_rho:  # absent means 0 (independent draws): earlier files stay as they were
                    attrs["noise_rho"] = noise_rho
                if grip_noise:  # likewise: absent means no gripper releases
                    attrs["grip_noise"] = grip_noise
                    attrs["grip_releases"] = ex.releases
                    if grip_release or grip_window:  # absent: the defaults (1-3 steps, hold steps 0-6)
                        attrs["grip_release"] = list(ex.grip_release)
                        attrs["grip_window"] = list(ex.grip_window)
                write_demo(data, next_demo_name(data), rec, attrs, compression, store_next)
                have_demo.add(idx)
                n_ok += 1
                if progress is not None:
                    progress.update(1)
            data.attrs["attempts_json"] = json.dumps(attempts)
            data.attrs["num_demos"] = n_ok
            f.flush()
    env.close()
    summary.update({"demos": n_ok, "attempts": n_try,
                    "failed": [a["init_state_idx"] for a in attempts if not a["success"]]})
    return summary


def summarize(out_dir: str, suite: str) -> dict:
    """What a collection produced, from the HDF5 files alone: per task the demos, the attempts
    (successes and failed init states), steps and seconds per attempt, and the file's sha256."""
    import hashlib

    import h5py

    tasks = []
    for path in sorted(glob.glob(os.path.join(out_dir, suite, "*_demo.hdf5"))):
        with h5py.File(path, "r") as f:
            d = f["data"]
            att = json.loads(d.attrs.get("attempts_json", "[]"))
            demos = [k for k in d.keys() if k.startswith("demo_") and d[k].attrs.get("complete", False)]
            noise = sorted({float(d[k].attrs.get("noise", 0.0)) for k in demos})
            rot_noise = sorted({float(d[k].attrs.get("rot_noise", 0.0)) for k in demos})
            noise_rho = sorted({float(d[k].attrs.get("noise_rho", 0.0)) for k in demos})
            grip_noise = sorted({float(d[k].attrs.get("grip_noise", 0.0)) for k in demos})
            releases = [int(d[k].attrs.get("grip_releases", 0)) for k in demos]
            tasks.append({
                "task_id": int(d.attrs["task_id"]), "task_name": str(d.attrs["task_name"]),
                "demos": len(demos), "attempts": len(att),
                "successes": sum(bool(a["success"]) for a in att),
                "failed_init_states": [a["init_state_idx"] for a in att if not a["success"]],
                "init_states": sorted(int(d[k].attrs["init_state_idx"]) for k in demos),
                "noise": noise, "rot_noise": rot_noise, "mean_steps": float(np.mean([a["steps"] for a in att])) if att else None,
                "mean_seconds": float(np.mean([a["seconds"] for a in att])) if att else None,
                # only where some demo has correlated xyz noise: earlier summaries stay as they were
                **({"noise_rho": noise_rho} if any(noise_rho) else {}),
                # and where some demo has gripper releases: the noise and the demos with one
                **({"grip_noise": grip_noise, "demos_with_release": sum(r > 0 for r in releases),
                    "release_steps": sum(releases)} if any(grip_noise) else {}),
            })
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        tasks[-1].update({"file": os.path.basename(path), "sha256": h.hexdigest()})
    tasks.sort(key=lambda t: t["task_id"])
    return {"suite": suite, "tasks": tasks, "demos": sum(t["demos"] for t in tasks),
            "attempts": sum(t["attempts"] for t in tasks), "successes": sum(t["successes"] for t in tasks)}


def _pair(spec: str) -> tuple:
    """argparse type: ``"LO-HI"`` (or ``"N"``) -> (LO, HI)."""
    lo, _, hi = spec.partition("-")
    try:
        return int(lo), int(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO-HI (two integers), got {spec!r}") from None


def main(argv=None):
    from tqdm import tqdm

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default=None, help="e.g. 0-9 or 1,3 (default all)")
    p.add_argument("--episodes", type=int, default=5, help="successful demos wanted per task")
    p.add_argument("--max-attempts", type=int, default=None, help="per task (default 2*episodes)")
    p.add_argument("--retries", type=int, default=0,
                   help="after one pass over --init-states, up to N more passes over the init states still "
                   "without a demo, each attempt with another noise draw (default 0)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--image-size", type=int, default=128, choices=[128, 224, 256])
    p.add_argument("--render-size", type=int, default=256)
    p.add_argument("--noise", type=float, default=0.0, help="std of Gaussian noise on a[:3]")
    p.add_argument("--noise-rho", type=float, default=0.0,
                   help="step-to-step correlation of that noise (an Ornstein-Uhlenbeck process of "
                        "stationary std --noise); 0: independent draws per step")
    p.add_argument("--rot-noise", type=float, default=0.0,
                   help="stationary std of Ornstein-Uhlenbeck noise on the executed rotation a[3:6] "
                        "(not during close/open holds); the labels stay the expert's")
    p.add_argument("--rot-noise-rho", type=float, default=0.9, help="its step-to-step correlation")
    p.add_argument("--grip-noise", type=float, default=0.0,
                   help="per-step probability, in the close hold's --grip-window steps, of starting a "
                        "--grip-release step release: the executed gripper opens, the label stays "
                        "closed (DART for the gripper); 0: none")
    p.add_argument("--grip-release", type=_pair, default=None, metavar="LO-HI",
                   help="release length in steps, inclusive (default 1-3)")
    p.add_argument("--grip-window", type=_pair, default=None, metavar="LO-HI",
                   help="close-hold steps in which a release may begin, inclusive (default 0-6: the "
                        "hold's first half)")
    p.add_argument("--expert-variant", choices=list(X.WaypointExpert.VARIANTS), default="default",
                   help="settle: close/open holds end when the fingers stop moving, capped descent speed; "
                        "press: the close starts 0.5-2.5 cm above the grasp point and the descent goes on")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--next", choices=["final", "full"], default="final",
                   help="full: also store next_obs/agentview_rgb (doubles the size); final: only "
                        "final_obs/agentview_rgb (the frame after the last action)")
    p.add_argument("--no-compression", action="store_true")
    p.add_argument("--drop-noops", action="store_true")
    p.add_argument("--init-states", default=None,
                   help="init states to draw demos from, e.g. 0-44 (default all); keep the rest for "
                        "evaluation")
    p.add_argument("--summary", default=None,
                   help="write summarize(out, suite) as JSON here (after collecting; with "
                        "--summary-only, without collecting)")
    p.add_argument("--summary-only", action="store_true")
    a = p.parse_args(argv)
    try:  # before any file is opened: a bad value loses nothing
        X.WaypointExpert.grip_params(a.grip_release, a.grip_window)
    except ValueError as e:
        p.error(str(e))
    if not 0.0 <= a.grip_noise < 1.0:
        p.error(f"--grip-noise must be in [0, 1), got {a.grip_noise}")
    if a.summary_only:
        res = summarize(a.out, a.suite)
        text = json.dumps(res, indent=1)
        if a.summary:
            with open(a.summary, "w") as f:
                f.write(text + "\n")
        print(text)
        return res
    init_states = None
    if a.init_states:
        lo, _, hi = a.init_states.partition("-")
        init_states = range(int(lo), int(hi or lo) + 1)
    bench = E.get_suite(a.suite)
    tids = XE._task_ids(a.tasks, bench.n_tasks)
    summaries = []
    with tqdm(total=len(tids) * a.episodes, desc=f"{a.suite} demos", unit="demo") as bar:
        for tid in tids:
            s = collect_task(a.suite, tid, a.episodes, a.out, image_size=a.image_size,
                             render_size=a.render_size, noise=a.noise, seed=a.seed,
                             max_attempts=a.max_attempts, store_next=a.next,
                             compression=None if a.no_compression else "gzip",
                             drop_noops=a.drop_noops, init_states=init_states, progress=bar,
                             retries=a.retries,
                             expert_variant=a.expert_variant, rot_noise=a.rot_noise,
                             rot_noise_rho=a.rot_noise_rho, noise_rho=a.noise_rho,
                             grip_noise=a.grip_noise, grip_release=a.grip_release,
                             grip_window=a.grip_window)
            summaries.append(s)
            bar.write(f"task {tid} {s['task_name']}: {s['demos']} demos / {s['attempts']} attempts"
                      + (f", failed init states {s['failed']}" if s["failed"] else ""))
    tot_d = sum(s["demos"] for s in summaries)
    tot_a = sum(s["attempts"] for s in summaries)
    print(json.dumps({"demos": tot_d, "attempts": tot_a, "tasks": summaries}, indent=1))
    if a.summary:
        with open(a.summary, "w") as f:
            f.write(json.dumps(summarize(a.out, a.suite), indent=1) + "\n")
    return summaries


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    os._exit(0)

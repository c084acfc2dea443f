"""DAgger rollouts: the Rust policy drives, the scripted expert labels every state it visits.

    python -m wasd_eval.dagger --config configs/libero-spatial-ar.toml \
        --suite libero_spatial --task 2 --init-states 5-14 --out data/dagger [--beta 0.0]
    python -m wasd_eval.dagger --config ... --tasks 0-9 --procs 2 ...   # one process per task,
                                  # at most 2 at a time, logs in <out>/task<t>.log

Why: a policy trained only on expert demonstrations never sees the states its own mistakes lead
to (the gripper closed 1.3 cm too high, fingers shut on nothing; ``fitting-single-task`` in docs/RESULTS.md), so
it has no label for getting out of them. Here each episode starts from one of the suite's fixed
init states; at every step the policy's action (through ``wasd.Policy``: the deploy path) is
executed — with probability ``--beta`` the expert's own action instead — and the expert in labeler
mode (``WaypointExpert(labeler=True)``: its phases follow the state and it re-approaches after a
failed grasp) labels the state before it.

Every episode, success or not, is written to ``<out>/<suite>/<task name>_dagger.hdf5`` in the
``wasd_sim.collect`` layout, ``actions`` = what was executed and ``expert_actions`` = the labels,
so ``wasd_train.pipeline --demos DEMOS <out>`` trains on the demonstrations plus the policy's own
states (the pipeline reads ``expert_actions`` by default). Init states already in the file are
skipped (resumable). Per episode it prints and stores: success, steps, how often the expert had to
restart the approach, how often the policy's gripper disagreed with the label, and the labeler's
phase at every step (``expert_phase``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .configs import load_config
from .run import libero_action, parse_ids, proprio_kwargs


def dagger_file(out_dir: str | Path, suite: str, task_name: str) -> Path:
    """Named apart from the demo files (``*_demo.hdf5``): the training pipeline keys episodes by
    file name."""
    return Path(out_dir) / suite / f"{task_name}_dagger.hdf5"


def rollout(env, policy, expert, episode: int, beta: float, rng: np.random.Generator, image_size: int,
            max_steps: int | None = None) -> tuple[dict, dict]:
    """One episode; returns (the record for ``write_demo``, a summary)."""
    from wasd_sim import collect as C
    from wasd_sim.geometry import GeometryTracker

    max_steps = int(max_steps or env.max_steps)
    obs = env.reset_to_init_state(episode)
    policy.reset()
    expert.reset(env)
    tracker = GeometryTracker()
    tracker.reset(env)
    rec = C.new_record()
    phases = []  # the labeler's phase at each step (diagnostics)
    success, steps, grip_disagree, from_expert = False, 0, 0, 0
    while steps < max_steps:
        label = np.asarray(expert.act(env, obs), np.float64)  # noise 0: the clean action
        phases.append(expert.phase.name)
        a, _ = policy.act(env.image(obs), env.instruction, step=steps,
                          **proprio_kwargs(policy, lambda: obs["robot0_gripper_qpos"]))
        a_env = libero_action(np.asarray(a, np.float32))
        grip_disagree += int(np.sign(a_env[6]) != np.sign(label[6]))
        use_expert = beta > 0 and rng.random() < beta
        from_expert += int(use_expert)
        executed = label if use_expert else a_env
        rec["states"].append(env.sim.get_state().flatten())
        prev = obs
        obs, r, done, _info = env.step(executed)
        tracker.step(env)
        C.record_step(rec, env, prev, executed, label, r, obs, image_size)
        steps += 1
        if done:
            success = True
            break
    rec["geometry"] = tracker.as_arrays()
    rec["expert_phase"] = phases
    mins = tracker.episode_min()
    summary = {"init_state_idx": int(episode), "success": bool(success), "steps": steps,
               "expert_restarts": int(expert.restarts), "gripper_disagreement": grip_disagree / max(steps, 1),
               "expert_steps": from_expert,
               "min_finger_object_m": float(mins.get("finger_object", np.nan))}
    return rec, summary


def run_pool(jobs: list[tuple[int, list[str], Path]], procs: int, poll_s: float = 0.2) -> dict[int, int]:
    """Runs ``(key, argv, log)`` jobs as child processes, at most ``procs`` at a time, starting the
    next one as soon as any running one ends (not the oldest: one slow task does not idle a core);
    each child's stdout and stderr are appended to its log (a resumed round keeps the first run's
    lines), after a header line with the time and command. Returns every key's exit status."""
    if procs < 1:
        raise ValueError(f"procs must be >= 1, got {procs}")
    pending, running, rcs = list(jobs), {}, {}
    try:
        while pending or running:
            while pending and len(running) < procs:
                key, argv, log = pending.pop(0)
                log.parent.mkdir(parents=True, exist_ok=True)
                with open(log, "a") as fh:
                    fh.write(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(argv)}\n")
                    fh.flush()
                    running[key] = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT)
            for key, proc in list(running.items()):
                if proc.poll() is not None:
                    rcs[key] = proc.returncode
                    del running[key]
            if running:
                time.sleep(poll_s)
    finally:  # interrupted: end the children this call started, and only those
        for proc in running.values():
            proc.terminate()
    return rcs


def child_argv(a, task: int) -> list[str]:
    """The one-task command line for ``--tasks``' child ``task``, built from the parsed options
    (so an abbreviated or ``--opt=v`` option reaches the child as argparse understood it)."""
    args = ["--config", a.config, "--suite", a.suite, "--task", str(task), "--init-states", a.init_states,
            "--out", a.out, "--beta", repr(float(a.beta)), "--expert-variant", a.expert_variant,
            "--seed", str(a.seed), "--image-size", str(a.image_size)]
    if a.max_steps is not None:
        args += ["--max-steps", str(a.max_steps)]
    return args


def main_tasks(a) -> None:
    """``--tasks``: the same command once per task (``--task t``), ``--procs`` side by side."""
    tasks = parse_ids(a.tasks)
    jobs = [(t, [sys.executable, "-m", "wasd_eval.dagger", *child_argv(a, t)], Path(a.out) / f"task{t}.log")
            for t in tasks]
    t0 = time.time()
    rcs = run_pool(jobs, a.procs)
    failed = [t for t in tasks if rcs.get(t) != 0]
    print(json.dumps({"time": time.strftime("%Y-%m-%d %H:%M:%S"), "tasks": tasks, "procs": a.procs,
                      "init_states": a.init_states, "seconds": round(time.time() - t0, 1),
                      "exit_status": {str(t): rcs.get(t) for t in tasks}}))  # one line per call
    if failed:
        raise SystemExit("wasd_eval.dagger failed on task(s) " + ", ".join(
            f"{t} (log: {Path(a.out) / f'task{t}.log'})" for t in failed))


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="wasd TOML policy config (the policy that drives)")
    p.add_argument("--suite", default="libero_spatial")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--task", type=int, help="one task id")
    which.add_argument("--tasks", help="several tasks ('0-9' or '1,3'): one child process each")
    p.add_argument("--procs", type=int, default=1, help="with --tasks: child processes side by side")
    p.add_argument("--init-states", required=True, help="'5-14' or '5,7,9'")
    p.add_argument("--out", required=True, help="output directory (<out>/<suite>/<task>_dagger.hdf5)")
    p.add_argument("--beta", type=float, default=0.0, help="probability of executing the expert's action per step")
    p.add_argument("--expert-variant", default="default", help="the labeler's variant (wasd_sim.experts)")
    p.add_argument("--seed", type=int, default=0, help="env seed and the beta coin")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--image-size", type=int, default=128, help="stored frame size (as wasd_sim.collect)")
    return p


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    a = parser().parse_args(argv)
    if not 0.0 <= a.beta <= 1.0:
        raise SystemExit(f"--beta must be in [0, 1], got {a.beta}")
    if a.procs < 1:
        raise SystemExit(f"--procs must be >= 1, got {a.procs}")

    import h5py
    import wasd
    from wasd_sim import collect as C
    from wasd_sim import experts as X
    from wasd_sim.env import make_env

    if a.expert_variant not in X.WaypointExpert.VARIANTS:  # before the policy and the env are loaded
        raise SystemExit(f"--expert-variant must be one of {', '.join(X.WaypointExpert.VARIANTS)}, "
                         f"got {a.expert_variant!r}")
    if a.tasks is not None:
        try:
            parse_ids(a.tasks)
        except ValueError:
            raise SystemExit(f"--tasks: expected e.g. '0-9' or '1,3', got {a.tasks!r}") from None
        return main_tasks(a)

    info = load_config(a.config)
    policy = wasd.Policy.from_config(str(info.path))
    env = make_env(a.suite, a.task, resolution=256, seed=a.seed)
    path = dagger_file(a.out, a.suite, env.task.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    results = []
    try:
        with h5py.File(path, "a") as f:
            data, _, done = C.load_state(f)
            if "suite" not in data.attrs:
                C.init_file_attrs(data, env, a.image_size, 256, a.expert_variant,
                                  source="wasd_eval.dagger", policy_config=str(a.config),
                                  policy_model=json.dumps(info.as_record()))
            elif str(data.attrs.get("expert_variant", "default")) != a.expert_variant:
                raise SystemExit(f"{path} was labelled by expert variant {data.attrs['expert_variant']!r}")
            for ep in parse_ids(a.init_states):
                if ep in done:
                    print(f"[dagger] init state {ep}: already in {path}", file=sys.stderr)
                    continue
                t0 = time.time()
                expert = X.WaypointExpert(a.suite, env.task.name, variant=a.expert_variant, labeler=True)
                rng = np.random.default_rng([a.seed, ep])
                rec, s = rollout(env, policy, expert, ep, a.beta, rng, a.image_size, a.max_steps)
                C.write_demo(data, C.next_demo_name(data), rec, {**s, "beta": a.beta, "seed": a.seed}, "gzip",
                             extra={"expert_phase": np.array(rec["expert_phase"], dtype="S8")})
                data.attrs["num_demos"] = sum(1 for k in data if k.startswith("demo_"))
                f.flush()
                s["seconds"] = round(time.time() - t0, 1)
                results.append(s)
                print(f"[dagger] init state {ep}: {'success' if s['success'] else 'fail'} in {s['steps']} steps, "
                      f"expert restarts {s['expert_restarts']}, gripper disagreement {s['gripper_disagreement']:.2f} "
                      f"({s['seconds']} s)", file=sys.stderr)
    finally:
        env.close()
    print(json.dumps({"file": str(path), "episodes": results}, indent=1))


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # skip robosuite's EGL teardown noise at interpreter exit

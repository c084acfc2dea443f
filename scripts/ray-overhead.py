"""Where the Ray path of the evaluator spends time on this machine (docs/SCALING.md).

    .venv-sim/bin/python scripts/ray-overhead.py alone [--episodes 25,26,27]
        the same tiny-config episodes (libero_spatial task 0, 50 steps) one at a time, first in
        this process, then in one Ray worker of a local instance: the sum of their episode walls
        each way, the CPU seconds of each thread of the process that ran them (MuJoCo's llvmpipe
        threads, Ray's own), and how long `ray.init` and `ray.shutdown` took.
    .venv-sim/bin/python scripts/ray-overhead.py daemons -- CMD ...
        runs CMD (e.g. `MODES=ray ROUNDS=1 ./scripts/eval-throughput.sh`) and prints the CPU
        seconds each process used while it ran (/proc/<pid>/stat ticks, sampled twice a second,
        so processes shorter than half a second are missed).
"""
from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "python" / "wasd-eval"))
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")


def job(episode: int) -> dict:
    """The episodes measured: the tiny AR config, libero_spatial task 0, 50 steps."""
    return {"suite": "libero_spatial", "task": 0, "episode": episode,
            "config_path": str(ROOT / "configs" / "tiny-ar.toml"), "max_steps": 50, "resolution": 256,
            "seed": 0}


def thread_cpu() -> dict:
    """CPU seconds of each thread of this process, by `name:tid`."""
    hz, out = os.sysconf("SC_CLK_TCK"), {}
    for t in os.listdir(f"/proc/{os.getpid()}/task"):
        st = open(f"/proc/{os.getpid()}/task/{t}/stat").read()
        rest = st.rsplit(")", 1)[1].split()
        out[f"{st.split('(')[1].split(')')[0]}:{t}"] = (int(rest[11]) + int(rest[12])) / hz
    return out


def episodes(eps: list[int]) -> tuple[float, dict]:
    """Runs `eps` here (after a warm-up episode) as the evaluator's workers do, without touching
    Ray (``_run_one`` would start it); their wall sum and each thread's CPU meanwhile."""
    import wasd
    from wasd_sim.env import make_env

    from wasd_eval.configs import load_config
    from wasd_eval.run import run_episode

    j = job(eps[0])
    info = load_config(j["config_path"])
    policy = wasd.Policy.from_config(str(info.path))
    env = make_env(j["suite"], j["task"], resolution=j["resolution"], fast_render=True, seed=j["seed"])
    run_episode(env, policy, info, 45, j["max_steps"])  # warm: imports, env, policy
    before = thread_cpu()
    wall = sum(run_episode(env, policy, info, e, j["max_steps"]).record["episode_wall_s"] for e in eps)
    after = thread_cpu()
    env.close()
    return wall, {k: round(v - before.get(k, 0.0), 2) for k, v in after.items() if v - before.get(k, 0.0) > 0}


def alone(eps: list[int]) -> None:
    wall, threads = episodes(eps)
    print(f"in this process: {len(eps)} episodes, wall {wall:.2f} s; thread CPU s {threads}")
    import ray

    os.environ.setdefault("RAY_worker_niceness", "0")
    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=1, include_dashboard=False, object_store_memory=128 * 1024 * 1024)
    t1 = time.perf_counter()
    wall, threads = ray.get(ray.remote(episodes).options(num_cpus=1).remote(eps))
    t2 = time.perf_counter()
    ray.shutdown()
    t3 = time.perf_counter()
    print(f"in a Ray worker: {len(eps)} episodes, wall {wall:.2f} s; thread CPU s {threads}")
    print(f"ray.init {t1 - t0:.2f} s, ray.shutdown {t3 - t2:.2f} s")


def daemons(cmd: list[str]) -> None:
    hz = os.sysconf("SC_CLK_TCK")
    first, last, names = {}, {}, {}
    proc = subprocess.Popen(cmd)
    while proc.poll() is None:
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                st = open(f"/proc/{pid}/stat").read()
                cmdline = open(f"/proc/{pid}/cmdline").read().replace("\0", " ").strip()
            except OSError:
                continue
            rest = st.rsplit(")", 1)[1].split()
            key = (pid, st.split("(")[1].split(")")[0])
            ticks = int(rest[11]) + int(rest[12])
            first.setdefault(key, ticks)
            last[key] = ticks
            names[key] = (cmdline or key[1])[:100]
        time.sleep(0.5)
    used = collections.Counter()
    for k, t in last.items():
        if t > first[k]:
            used[names[k]] += (t - first[k]) / hz
    for name, s in used.most_common(20):
        print(f"{s:8.2f} s  {name}")
    sys.exit(proc.returncode)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    a = sub.add_parser("alone")
    a.add_argument("--episodes", default="25,26,27", help="validation init states, comma-separated")
    d = sub.add_parser("daemons")
    d.add_argument("cmd", nargs=argparse.REMAINDER)
    args = ap.parse_args()
    if args.what == "alone":
        alone([int(x) for x in args.episodes.split(",")])
    else:
        daemons([c for c in args.cmd if c != "--"] or ap.error("daemons needs a command"))


if __name__ == "__main__":
    main()

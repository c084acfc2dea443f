"""The closed-loop grid on a Ray cluster: ``python -m wasd_eval.run ... --ray [ADDRESS]``.

    python -m wasd_eval.run --suites libero_spatial --tasks 0-9 --episodes 0-49 \
        --configs configs/a.toml configs/b.toml --out data/eval/run.jsonl --ray            # own local Ray
    ... --ray 10.0.0.1:6379        # a cluster started with `ray start --head` (see docs/SCALING.md)

* The same grid as the local path (``--suites/--tasks/--episodes/--configs/--shard``, the same
  record keys, the same resume rule): every (suite, task, episode, config) record not yet in
  ``--out`` becomes one Ray task. A task runs in a Ray worker process, which is started by Ray's
  raylet (never forked from the driver), builds its own LIBERO env there (MuJoCo/EGL state is
  never copied between processes) and keeps it and its ``wasd.Policy`` objects for the next tasks
  it gets (the env is rebuilt before every episode anyway, ``LiberoEnv.fresh_env_per_episode``).
* Resources: each task asks for ``--ray-cpus-per-worker`` CPUs (default 1) and
  ``--ray-gpus-per-worker`` GPUs (default 0), so Ray runs as many at once as the cluster's
  resources allow (``--ray-workers`` caps the tasks in flight below that).
* A task whose worker process dies (killed, OOM, node lost) is retried by Ray on another worker,
  up to ``--ray-max-retries`` times; an exception inside an episode is recorded in the record's
  ``error`` as on the local path. A task that still fails is reported and left out of the file,
  so rerunning the same command runs just the missing records.
* Only the driver writes ``--out``: it appends each record (flushed and fsynced) as its task
  finishes, in completion order, not plan order, and prints one progress line per record.
  A key is written at most once per run, and a rerun skips what the file already holds.
* Besides the local path's fields a record carries ``runner`` ("ray"), ``ray_node`` (the node id)
  and ``worker_pid``; ``host`` is the worker's machine. Before writing, the driver checks that the
  worker's config (``config_path``, model hashes, ...) is the one the driver loaded: a node with
  other models at the same paths fails loudly instead of mixing results.
* Workers need what the driver needs, at the same paths: the sim venv (wasd-sim, the ``wasd``
  wheel, wasd-eval) and the configs and models (docs/SCALING.md).
"""
from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

# environment variables the driver hands to its workers (set there only when not set already)
PASS_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "MUJOCO_EGL_DEVICE_ID")
# test hook, see _HoldAtStep
TEST_HOLD_ENV = "WASD_EVAL_RAY_TEST_HOLD"


def add_arguments(p) -> None:
    """The ``--ray-*`` options of ``wasd_eval.run`` (``--ray`` itself is run.py's)."""
    g = p.add_argument_group("Ray (with --ray)")
    g.add_argument("--ray-cpus-per-worker", type=float, default=1.0, metavar="N",
                   help="CPUs each episode task asks for (default 1)")
    g.add_argument("--ray-gpus-per-worker", type=float, default=0.0, metavar="N",
                   help="GPUs each episode task asks for (default 0; e.g. 0.25 to pack 4 on a GPU)")
    g.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help="at most N episode tasks in flight (default: as many as the cluster's resources allow)")
    g.add_argument("--ray-max-retries", type=int, default=3, metavar="N",
                   help="times an episode whose worker died is retried on another worker (default 3)")
    g.add_argument("--ray-num-cpus", type=int, default=None, metavar="N",
                   help="with --ray and no ADDRESS: CPUs of the local Ray instance started (default: all)")
    g.add_argument("--ray-policy-service", action="store_true",
                   help="one Ray actor holds the wasd.Policy objects and every simulator worker calls it "
                   "(instead of loading every model in every worker); --ray-gpus-per-worker then applies "
                   "to the service")
    g.add_argument("--ray-service-cpus", type=float, default=1.0, metavar="N",
                   help="CPUs the policy service asks for (default 1)")


class _HoldAtStep:
    """Test hook (``WASD_EVAL_RAY_TEST_HOLD=DIR`` in the driver's environment): before the policy
    acts at step 2 of an episode, the worker writes its pid to ``DIR/<pid>.<record key>.pid``
    (and, with the policy service, the service's to ``DIR/<pid>.service``) and waits until
    ``DIR/release`` exists (at most 120 s), so that a test can kill the worker or the service by
    its pid in the middle of an episode. The actions are the wrapped policy's own."""

    STEP = 2

    def __init__(self, policy, hold_dir: str, tag: str):
        self._p, self._dir, self._tag = policy, Path(hold_dir), tag

    def __getattr__(self, name):
        return getattr(self._p, name)

    def act(self, img, instruction, step=0, **kw):
        if step == self.STEP:
            spid = getattr(self._p, "service_pid", None)
            marks = [(f"{spid}.service", spid)] if spid is not None else []
            for name, pid in marks + [(f"{os.getpid()}.{self._tag}.pid", os.getpid())]:
                tmp = self._dir / f"{name}.tmp"
                tmp.write_text(str(pid))
                tmp.rename(self._dir / name)
            deadline = time.monotonic() + 120.0
            while not (self._dir / "release").exists() and time.monotonic() < deadline:
                time.sleep(0.05)
        return self._p.act(img, instruction, step=step, **kw)


class PolicyServiceLost(Exception):
    """The policy service died during an episode: the episode is rerun (Ray restarts the service)."""


class ServiceRestarted(LookupError):
    """A call named a policy slot the service does not hold: it restarted since the slot was
    acquired (its policies and their episode state are gone)."""


class PolicyService:
    """The Ray actor of ``--ray-policy-service``: ``wasd.Policy`` objects for many simulator
    workers. A policy carries an episode's state, so each episode acquires one of its config's
    (made on first need, reused after ``release``) and calls ``act`` on it; calls run on the
    actor's threads (``max_concurrency``), and ``wasd.Policy.act`` releases the GIL."""

    def __init__(self):
        import threading

        self._lock = threading.Lock()
        self._free: dict = {}  # config path -> [slot]
        self._slots: dict = {}  # slot -> (config path, wasd.Policy)
        self._next = 0

    def acquire(self, config_path: str) -> tuple[int, dict]:
        """A policy of this config for one episode: (slot, its is_lossless / proprio_dim / proprio_name)."""
        import wasd

        with self._lock:
            free = self._free.setdefault(config_path, [])
            if free:
                slot = free.pop()
            else:
                slot, self._next = self._next, self._next + 1
        if slot not in self._slots:
            self._slots[slot] = (config_path, wasd.Policy.from_config(config_path))
        pol = self._slots[slot][1]
        return slot, {"is_lossless": bool(pol.is_lossless), "proprio_dim": getattr(pol, "proprio_dim", None),
                      "proprio_name": getattr(pol, "proprio_name", None), "pid": os.getpid()}

    def _policy(self, slot: int):
        if slot not in self._slots:
            raise ServiceRestarted(f"policy slot {slot} is not held here (the service restarted)")
        return self._slots[slot][1]

    def reset(self, slot: int) -> None:
        self._policy(slot).reset()

    def act(self, slot: int, img, instruction: str, step: int, kw: dict):
        return self._policy(slot).act(img, instruction, step=step, **kw)

    def release(self, slot: int) -> None:
        with self._lock:
            self._free.setdefault(self._slots[slot][0], []).append(slot)


class _ServicePolicy:
    """A simulator worker's stand-in for ``wasd.Policy`` that calls a ``PolicyService``. A lost
    service raises ``PolicyServiceLost`` and is remembered (``lost``: ``run_episode`` turns an
    exception during the steps into the record's ``error``), so the task fails and is rerun
    instead of recording a policy error."""

    def __init__(self, service, config_path: str):
        import ray

        self._ray, self._svc = ray, service
        self.lost = None
        self._slot, meta = self._call(service.acquire, config_path)
        self.is_lossless = meta["is_lossless"]
        self.proprio_dim = meta["proprio_dim"]
        self.proprio_name = meta["proprio_name"]
        self.service_pid = meta["pid"]

    def _call(self, method, *args):
        try:
            return self._ray.get(method.remote(*args))
        except self._ray.exceptions.RayActorError as e:
            self.lost = e
            raise PolicyServiceLost(f"the policy service died: {e}") from e
        except self._ray.exceptions.RayTaskError as e:
            if not isinstance(getattr(e, "cause", None), ServiceRestarted):
                raise
            self.lost = e  # the service came back without this episode's policy
            raise PolicyServiceLost(f"the policy service restarted: {e.cause}") from e

    def reset(self):
        self._call(self._svc.reset, self._slot)

    def act(self, img, instruction, step=0, **kw):
        return self._call(self._svc.act, self._slot, img, instruction, step, kw)

    def release(self):
        if self.lost is None:
            self._svc.release.remote(self._slot)


# per worker process: wasd.Policy objects by config path, the current LIBERO env
_WORKER: dict = {"policies": {}, "env": None, "env_key": None}


def _run_one(job: dict) -> dict:
    """One record, in a Ray worker process (``job``: plain data, see ``run_ray``)."""
    for k, v in job["env"].items():
        os.environ.setdefault(k, v)
    import ray
    import wasd
    from wasd_sim.env import make_env

    from .configs import load_config
    from .run import run_episode

    info = load_config(job["config_path"])
    service = job.get("service")
    if service is not None:
        policy = _ServicePolicy(service, job["config_path"])
    elif job.get("policy_server"):
        from .remote import RemotePolicy

        servers = _WORKER.setdefault("servers", {})
        if job["policy_server"] not in servers:
            servers[job["policy_server"]] = RemotePolicy(job["policy_server"], expect_name=info.name)
        policy = servers[job["policy_server"]]
    else:
        policies = _WORKER["policies"]
        if job["config_path"] not in policies:
            policies[job["config_path"]] = wasd.Policy.from_config(str(info.path))
        policy = policies[job["config_path"]]
    env_key = (job["suite"], job["task"], job["resolution"], job["fast_render"], job["seed"])
    if _WORKER["env_key"] != env_key:
        if _WORKER["env"] is not None:
            _WORKER["env"].close()
            _WORKER["env"] = _WORKER["env_key"] = None
        _WORKER["env"] = make_env(job["suite"], job["task"], resolution=job["resolution"],
                                  fast_render=job["fast_render"], seed=job["seed"])
        _WORKER["env_key"] = env_key
    if job.get("test_hold"):
        tag = f"{job['suite']}-t{job['task']}-e{job['episode']}-{info.id}"
        policy = _HoldAtStep(policy, job["test_hold"], tag)
    r = run_episode(_WORKER["env"], policy, info, job["episode"], job["max_steps"],
                    override=job["override"]).record
    if service is not None:
        if policy.lost is not None:
            raise PolicyServiceLost(f"the policy service died during the episode: {policy.lost}")
        policy.release()
    r["policy_service"] = service is not None
    r["policy_server"] = job.get("policy_server")
    r["host"] = platform.node()
    r["wasd_py"] = getattr(wasd, "__version__", None)
    r["runner"] = "ray"
    r["ray_node"] = ray.get_runtime_context().get_node_id()
    r["worker_pid"] = os.getpid()
    r["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    return r


def _init_ray(address: str, num_cpus: int | None) -> bool:
    """Connects to (ADDRESS) or starts (no ADDRESS) Ray; True when this call started it (and so
    the caller shuts it down). An already initialized Ray (a test's) is used as it is."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        ray.init(address=address, log_to_driver=True)
    else:
        # Ray starts its workers at nice 15 (its control plane first); the local path runs at
        # the shell's niceness, and on a machine shared with other jobs the niced workers starve
        os.environ.setdefault("RAY_worker_niceness", "0")
        # a small object store: the only objects are the records (a few KB each). "local": a new
        # instance of our own even when this machine runs a cluster (`ray start`), which a bare
        # ray.init() would join, refusing num_cpus; `--ray auto` is how to use that cluster
        ray.init(address="local", num_cpus=num_cpus, include_dashboard=False,
                 object_store_memory=128 * 1024 * 1024)
    return True


def _fmt_rate(n: int, dt: float) -> str:
    return f"{3600.0 * n / dt:.0f} ep/h" if dt > 0 and n else "-"


def run_ray(a, argv, override) -> None:
    """``wasd_eval.run`` with ``--ray``: plans like the local path, runs every record as a Ray task,
    appends the results to ``a.out`` from this process only. Exits non-zero when records failed."""
    try:
        import ray
    except ImportError:
        raise SystemExit("--ray needs the ray package: pip install -e 'python/wasd-eval[ray]'") from None

    from .run import prepare_run

    shard, infos, groups, out, done, command = prepare_run(a, argv, override)

    from wasd_sim.env import MAX_STEPS

    from .remote import policy_servers

    servers = policy_servers(a.policy_server, infos)
    if servers and a.ray_policy_service:
        raise SystemExit("--policy-server and --ray-policy-service are two ways to share a policy; choose one")
    todo = []  # (key, job)
    env = {k: os.environ[k] for k in PASS_ENV if k in os.environ}
    for (s, t, e) in groups:
        for i in infos:
            key_ms = a.max_steps if a.max_steps is not None else MAX_STEPS[s]
            key = (s, t, e, i.id, key_ms)
            if key in done:
                continue
            todo.append((key, {
                "suite": s, "task": t, "episode": e, "config_path": str(i.path), "max_steps": a.max_steps,
                "resolution": a.resolution, "fast_render": not a.slow_render, "seed": a.seed,
                "override": override, "env": env, "test_hold": os.environ.get(TEST_HOLD_ENV),
                "policy_server": servers.get(i.id),
            }))
    skipped = len(groups) * len(infos) - len(todo)
    print(f"[wasd-eval] {len(groups)} episodes x {len(infos)} configs in shard {a.shard}: "
          f"{len(todo)} to run, {skipped} already in {out}", file=sys.stderr)
    if not todo:
        print(f"[wasd-eval] done: 0 episodes run -> {out}", file=sys.stderr)
        return
    by_id = {i.id: i.as_record() for i in infos}

    started = _init_ray(a.ray, a.ray_num_cpus)
    try:
        res = ray.cluster_resources()
        print(f"[wasd-eval] ray: {len(ray.nodes())} node(s), {res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs; "
              f"{a.ray_cpus_per_worker:g} CPU / {a.ray_gpus_per_worker:g} GPU per episode task", file=sys.stderr)
        gpus = a.ray_gpus_per_worker
        if a.ray_policy_service:
            # A task blocked in ray.get (on the service) hands its CPU back to Ray, which would then
            # start more simulators than the CPUs allow: cap the tasks in flight instead.
            if a.ray_workers is None:
                free = res.get("CPU", 1.0) - a.ray_service_cpus
                a.ray_workers = max(1, int(free // max(a.ray_cpus_per_worker, 0.01)))
            threads = 2 * a.ray_workers + 2  # every episode in flight blocks in act; acquire/release
            service = ray.remote(PolicyService).options(
                num_cpus=a.ray_service_cpus, num_gpus=gpus, max_concurrency=threads, max_restarts=-1).remote()
            print(f"[wasd-eval] policy service: one actor, {a.ray_service_cpus:g} CPU / {gpus:g} GPU, "
                  f"{threads} threads; at most {a.ray_workers} episode tasks in flight", file=sys.stderr)
            for _, job in todo:
                job["service"] = service
            gpus = 0.0
        remote = ray.remote(_run_one).options(
            num_cpus=a.ray_cpus_per_worker, num_gpus=gpus, max_retries=a.ray_max_retries,
            retry_exceptions=[PolicyServiceLost] if a.ray_policy_service else False)
        _drive(ray, remote, todo, by_id, out, command, a)
    finally:
        if started:
            ray.shutdown()


def _check_record(r: dict, key: tuple, want: dict) -> str | None:
    """Why the worker's record does not belong to ``key`` / the driver's config, or None."""
    from .run import episode_key

    if episode_key(r) != key:
        return f"the worker returned the record of {episode_key(r)}"
    for k, v in want.items():
        if json.dumps(r.get(k), sort_keys=True) != json.dumps(v, sort_keys=True):
            return (f"{k} on {r.get('host')} is {r.get(k)!r}, the driver has {v!r}: "
                    "every node needs the same configs and models at the same paths")
    return None


def _drive(ray, remote, todo, by_id, out: Path, command: str, a) -> None:
    """Submits the tasks (at most ``a.ray_workers`` in flight), appends each finished record."""
    queue = list(reversed(todo))
    cap = a.ray_workers or len(todo)
    pending: dict = {}  # ObjectRef -> key
    written: set = set()
    failed: list[str] = []
    n_succ = n_run = 0
    t0 = time.perf_counter()
    total = len(todo)
    with open(out, "a", encoding="utf-8") as f:
        while queue or pending:
            while queue and len(pending) < cap:
                key, job = queue.pop()
                pending[remote.remote(job)] = key
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                key = pending.pop(ref)
                s, t, e, cid, _ms = key
                try:
                    r = ray.get(ref)
                except ray.exceptions.RayError as err:
                    first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                    failed.append(f"{s} t{t} e{e} {cid}: {type(err).__name__}: {first}")
                    print(f"[wasd-eval] FAILED {s} t{t} e{e} {cid}: {type(err).__name__}: {first}", file=sys.stderr)
                    continue
                why = _check_record(r, key, by_id[cid])
                if why is None and key in written:
                    why = "written already in this run"
                if why is not None:
                    failed.append(f"{s} t{t} e{e} {cid}: {why}")
                    print(f"[wasd-eval] REFUSED {s} t{t} e{e} {cid}: {why}", file=sys.stderr)
                    continue
                r["command"] = command
                r["shard"] = a.shard
                f.write(json.dumps(r, separators=(",", ":")) + "\n")
                f.flush()
                os.fsync(f.fileno())
                written.add(key)
                n_run += 1
                n_succ += r["success"]
                if not a.no_progress:
                    dt = time.perf_counter() - t0
                    print(f"[wasd-eval] {n_run + len(failed)}/{total} {s} t{t} e{e} {cid}: "
                          f"{'ok' if r['success'] else 'fail'} ({r['steps']} steps, L={r['accepted_length']:.2f}, "
                          f"{r['episode_wall_s']:.0f} s on {r['host']} pid {r['worker_pid']}); "
                          f"{dt:.0f} s, {_fmt_rate(n_run, dt)}", file=sys.stderr, flush=True)
    dt = time.perf_counter() - t0
    print(f"[wasd-eval] done: {n_run} episodes run in {dt:.0f} s ({_fmt_rate(n_run, dt)}), "
          f"{n_succ} successes -> {out}", file=sys.stderr)
    if failed:
        raise SystemExit(f"[wasd-eval] {len(failed)} of {total} episodes failed (not written; rerun the same "
                         "command to run them):\n  " + "\n  ".join(failed))

"""Closed-loop LIBERO evaluation: suites x tasks x episodes x decoding configurations.

    python -m wasd_eval.run --suites libero_spatial --tasks 0-9 --episodes 25-29,45-49 \
        --configs configs/a.toml configs/b.toml --out data/eval/run.jsonl [--shard 0/4]

* Every configuration runs the same episodes from the same init states (``init_states[episode]``)
  and the same env seed (``wasd_sim.env`` reseeds per episode: ``seed * 100003 + episode``), one
  configuration after the other within each episode, on the same machine, so latencies compare.
* One JSON line per (suite, task, episode, configuration), appended and flushed as each episode
  finishes. Re-running the same command skips what the file already has (resume after a crash;
  a torn last line is ignored and rewritten).
* ``--shard i/n`` keeps the (suite, task, episode) groups whose index is ``i`` mod ``n``: all
  configurations of an episode stay in one shard.
* Image path: the env's rotated agentview frame (uint8 HxWx3) goes to the policy as is; the Rust
  side resizes it to the model's input. Actions: the policy's un-normalized action (gripper in
  OpenVLA's [0, 1]) gets LIBERO's post-processing ``g = -sign(2g - 1)`` before ``env.step``.
* ``--diagnostic-hold-tilt`` is a diagnostic, not a policy: the executed action's roll and pitch
  rates a[3:5] are replaced by the scripted expert's proportional controller
  (``wasd_sim.experts.ROT_GAIN`` times ``wasd_sim.geometry.untilt_rotvec``) that turns the gripper's
  approach axis to point straight down, while the policy still drives position, yaw (a[5]) and the gripper. ``--diagnostic-hold-tilt start``
  (override ``hold-start-tilt``) aims instead at the start pose's approach axis turned by the yaw
  made since the start (``wasd_sim.geometry.yaw_carried_axis``), where the expert keeps it (LIBERO's
  start poses are 3.1-3.5 degrees off vertical: ``git show 30ba686:results/hold-tilt/start-tilt-demos.txt``). Its success rate says how much of a policy's failure comes from the
  gripper's tilt. It is recorded per episode (``executed_action_override``), the recorded action
  hashes stay those of the policy's own actions, and a results file never mixes runs with and
  without it.
* ``--diagnostic-action-filter grip=K,xyz=A`` (override ``filter:grip=K,xyz=A``, see
  ``ActionFilter``) post-processes the executed action the way a deployment might against a
  chattering policy: gripper hysteresis (switch only after K consecutive requests) and a moving
  average of the translation; ``close_hold=N`` (override ``filter:grip=K,xyz=A,close_hold=N``)
  holds the arm still and the gripper closed for N steps whenever the gripper closes, as the
  expert does. Recorded and kept apart like ``--diagnostic-hold-tilt``.
* Every record counts the policy's own chatter (before any override): ``policy_z_reversals``
  (steps whose z command reverses a full-scale one, both beyond +-0.5) and ``policy_gripper_flips``
  (open/close switches; an expert demo has about 2 per episode).
"""
from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import remote
from .configs import ConfigInfo, load_config

STAGES = ("vision", "world_bias", "prefill", "draft", "score", "verify", "commit", "decode", "glue", "total")
FORMAT = "wasd-eval/1"


def libero_action(a) -> np.ndarray:
    """OpenVLA -> LIBERO: gripper [0, 1] -> {-1, +1} by sign(2g - 1), then inverted (env -1 = open).
    Same as ``wasd_spec_loop::codec::libero_gripper``."""
    a = np.asarray(a, dtype=np.float64).copy()
    a[6] = -float(np.sign(2.0 * a[6] - 1.0))
    return a


# the robot state the evaluator can feed a target that declares one (manifest ``proprio``)
PROPRIO_NAMES = ("gripper_qpos",)


def proprio_kwargs(policy, state) -> dict:
    """``{"proprio": float32 [dim]}`` for ``policy.act`` when the policy's target declares a robot
    state (``policy.proprio_dim``), else ``{}``: older wheels (no ``proprio_dim``) and targets
    without proprio are called exactly as before, and ``state`` is not even read. ``state``: the
    gripper's finger joint positions (robosuite ``obs["robot0_gripper_qpos"]``, LIBERO HDF5
    ``obs/gripper_states[t]``), or a zero-argument callable returning them."""
    dim = getattr(policy, "proprio_dim", None)
    if not dim:
        return {}
    name = getattr(policy, "proprio_name", None)
    if name not in PROPRIO_NAMES:
        raise ValueError(f"the policy's target takes proprio {name!r} [{dim}]; the evaluator feeds "
                         f"only {', '.join(PROPRIO_NAMES)}")
    v = np.asarray(state() if callable(state) else state, dtype=np.float32).reshape(-1)
    if v.shape != (dim,):
        raise ValueError(f"the policy's target takes proprio {name} [{dim}], the state has {v.size} values")
    return {"proprio": v}


# executed-action overrides (diagnostics, see the module docstring); ``filter:<spec>`` as well
OVERRIDES = ("hold-tilt", "hold-start-tilt")


class ActionFilter:
    """Post-processing of the executed (LIBERO-convention) action, ``--diagnostic-action-filter``.

    * ``grip=K``: hysteresis on the gripper: the executed command switches to the other state only
      once the policy has asked for it on K consecutive steps (K = 1: the policy's own command).
    * ``xyz=A``: the executed translation is ``y_t = A * a_t + (1 - A) * y_(t-1)``, ``y_0 = a_0``
      (A = 1: the policy's own). Rotation passes through.
    * ``close_hold=N``: when the executed gripper command turns from open to close, the arm holds
      still with the gripper closed for N steps (that step included: translation and rotation 0,
      whatever the policy asks), as the scripted expert holds still while its fingers close
      (``wasd_sim.experts``: 15 steps; the fingers take ~9); then the policy drives again, its
      gripper requests through ``grip=K`` as before. 0 (the default) never holds.
    ``reset()`` before every episode."""

    PREFIX = "filter:"

    KEYS = ("grip", "xyz", "close_hold")

    def __init__(self, grip: int = 1, xyz: float = 1.0, close_hold: int = 0):
        if isinstance(grip, bool) or not isinstance(grip, int) or grip < 1:
            raise ValueError(f"action filter: grip must be an integer >= 1 (steps), got {grip!r}")
        if not (isinstance(xyz, (int, float)) and math.isfinite(xyz) and 0.0 < xyz <= 1.0):
            raise ValueError(f"action filter: xyz must be in (0, 1] (the new action's weight), got {xyz!r}")
        if isinstance(close_hold, bool) or not isinstance(close_hold, int) or close_hold < 0:
            raise ValueError(f"action filter: close_hold must be an integer >= 0 (steps), got {close_hold!r}")
        self.grip, self.xyz, self.close_hold = grip, float(xyz), close_hold
        self.reset()

    @classmethod
    def parse(cls, spec: str) -> "ActionFilter":
        """``"grip=3,xyz=0.5,close_hold=10"`` (any key may be left out; a ``filter:`` prefix is allowed)."""
        body = spec[len(cls.PREFIX):] if spec.startswith(cls.PREFIX) else spec
        kw: dict = {}
        for part in filter(None, (x.strip() for x in body.split(","))):
            key, eq, val = part.partition("=")
            if not eq or key not in cls.KEYS or key in kw:
                raise ValueError(f"action filter {spec!r}: expected 'grip=K,xyz=A,close_hold=N' (each at most once), "
                                 f"got {part!r}")
            try:
                kw[key] = float(val) if key == "xyz" else int(val)
            except ValueError:
                raise ValueError(f"action filter {spec!r}: {key} must be a number, got {val!r}") from None
        if not kw:
            raise ValueError(f"action filter {spec!r}: give grip=K, xyz=A and/or close_hold=N")
        return cls(**kw)

    @property
    def name(self) -> str:
        """The override recorded per episode: ``filter:grip=K,xyz=A`` (``,close_hold=N`` when N > 0)."""
        hold = f",close_hold={self.close_hold}" if self.close_hold else ""
        return f"{self.PREFIX}grip={self.grip},xyz={self.xyz:g}{hold}"

    def reset(self) -> None:
        self._grip_state: float | None = None
        self._pending = 0
        self._xyz: np.ndarray | None = None
        self._hold_left = 0
        self._executed_grip = -1.0  # LIBERO's episodes start with the gripper open

    def __call__(self, a: np.ndarray) -> np.ndarray:
        out = np.array(a, dtype=np.float64, copy=True)
        g = float(out[6])
        if self._grip_state is None or g == self._grip_state:
            self._grip_state, self._pending = g, 0
        else:
            self._pending += 1
            if self._pending >= self.grip:
                self._grip_state, self._pending = g, 0
        out[6] = self._grip_state
        if self.close_hold and self._hold_left == 0 and out[6] > 0 >= self._executed_grip:
            self._hold_left = self.close_hold
        if self._hold_left > 0:  # hold still, closed
            self._hold_left -= 1
            out[:6] = 0.0
            out[6] = self._grip_state = 1.0
            self._pending = 0
            self._xyz = np.zeros(3)
        else:
            self._xyz = out[:3].copy() if self._xyz is None else self.xyz * out[:3] + (1.0 - self.xyz) * self._xyz
            out[:3] = self._xyz
        self._executed_grip = float(out[6])
        return out


def chatter_counts(commands) -> tuple[int, int, int]:
    """(full-scale z reversals, gripper flips, transitions) of LIBERO-convention commands [T, 7]: a
    reversal is a step whose z and the step before's are both beyond +-0.5 with opposite signs, a
    flip a step whose gripper command differs from the step before's."""
    a = np.asarray(commands, dtype=np.float64).reshape(-1, 7)
    z0, z1 = a[:-1, 2], a[1:, 2]
    rev = int(np.sum((np.abs(z0) > 0.5) & (np.abs(z1) > 0.5) & (z0 * z1 < 0)))
    return rev, int(np.sum(a[1:, 6] != a[:-1, 6])), max(len(a) - 1, 0)


def resolve_override(override: str | None) -> ActionFilter | None:
    """Checks ``override`` (None, one of ``OVERRIDES`` or ``filter:<spec>``); the filter it names."""
    if override is None or override in OVERRIDES:
        return None
    if override.startswith(ActionFilter.PREFIX):
        return ActionFilter.parse(override)
    raise ValueError(f"unknown executed-action override {override!r}; known: {OVERRIDES} and filter:<spec>")


def parse_ids(spec: str, n: int | None = None) -> list[int]:
    """``"0-4,7"`` -> [0, 1, 2, 3, 4, 7]; ``"all"`` -> range(n)."""
    if spec == "all":
        if n is None:
            raise ValueError("'all' needs a known count")
        return list(range(n))
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def parse_shard(s: str) -> tuple[int, int]:
    i, n = (int(x) for x in s.split("/"))
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard {s}: need 0 <= i < n")
    return i, n


def episode_key(rec: dict) -> tuple:
    return (rec["suite"], int(rec["task"]), int(rec["episode"]), rec["config"], rec.get("max_steps"))


def read_records(path: str | Path) -> list[dict]:
    """Every complete record of a JSONL file, plain or gzip-compressed (``.gz``: how large
    committed records are kept); unparsable lines, e.g. a torn last line, are skipped."""
    p = Path(path)
    if not p.exists():
        return []
    out = []
    opener = gzip.open if p.suffix == ".gz" else open
    with opener(p, "rt", encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(r, dict) and r.get("format") == FORMAT:
                out.append(r)
    return out


def repair_tail(path: Path):
    """Drops a torn (unterminated) last line so the next append starts on a fresh line."""
    if not path.exists() or path.stat().st_size == 0:
        return
    with open(path, "rb+") as f:
        f.seek(-1, os.SEEK_END)
        if f.read(1) == b"\n":
            return
        f.seek(0)
        data = f.read()
        cut = data.rfind(b"\n") + 1
        f.seek(cut)
        f.truncate()


def summarize(xs) -> dict:
    if len(xs) == 0:
        return {"n": 0}
    a = np.asarray(xs, dtype=np.float64)
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
        "sum": float(a.sum()),
    }


def _finite(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


@dataclass
class EpisodeResult:
    record: dict
    actions: list  # raw policy actions (float32 lists), when recorded


class _PolicyStats:
    """What an episode's ``policy.act`` calls add up to: latencies, the Rust per-stage times,
    passes, rounds and tokens, round modes, and the hashes of the actions and tokens."""

    def __init__(self):
        self.lat_ms, self.act_us = [], []
        self.stage = dict.fromkeys(STAGES, 0.0)
        self.passes = self.rounds = self.accepted = self.drafter_passes = 0
        self.skipped = self.filled = self.reused = 0
        self.modes: dict[str, int] = {}  # rounds per mode (Autoregressive, Drafter, Retrieval, Skipped)
        self.h_actions, self.h_tokens = hashlib.sha256(), hashlib.sha256()

    def add(self, latency_ms: float, action, s: dict) -> np.ndarray:
        """One action and its stats dict; returns the action as contiguous float32."""
        self.lat_ms.append(latency_ms)
        tu = s["time_us"]
        for k in STAGES:
            self.stage[k] += tu[k]
        self.act_us.append(tu["total"])
        self.passes += s["target_passes"]
        self.rounds += s["rounds"]
        self.accepted += s["accepted_tokens"]
        self.drafter_passes += s["drafter_passes"]
        self.skipped += s["skipped_rounds"]
        self.filled += s["filled_tokens"]
        self.reused += s.get("reused_prefill_rows", 0)
        for m in s.get("modes") or ():
            self.modes[m] = self.modes.get(m, 0) + 1
        a32 = np.ascontiguousarray(action, dtype=np.float32)
        self.h_actions.update(a32.tobytes())
        self.h_tokens.update(np.asarray(s["tokens"], dtype=np.uint32).tobytes())
        return a32

    def as_record(self) -> dict:
        n = max(len(self.lat_ms), 1)
        return {
            "latency_ms": summarize(self.lat_ms),
            "latency_ms_steps": [round(x, 3) for x in self.lat_ms],
            "rust_total_us": summarize(self.act_us),
            "actions": len(self.lat_ms),
            "rounds": self.rounds,
            "accepted_tokens": self.accepted,
            "accepted_length": (1.0 + self.accepted / self.rounds) if self.rounds else 1.0,
            "target_passes": self.passes,
            "target_passes_per_action": self.passes / n,
            "drafter_passes_per_action": self.drafter_passes / n,
            "skipped_rounds": self.skipped,
            "filled_tokens": self.filled,
            "reused_prefill_rows_per_action": self.reused / n,
            "round_modes": dict(sorted(self.modes.items())),
            "stage_us_sum": self.stage,
            "actions_sha256": self.h_actions.hexdigest(),
            "tokens_sha256": self.h_tokens.hexdigest(),
        }


def run_episode(env, policy, info: ConfigInfo, episode: int, max_steps: int | None = None,
                record_actions: bool = False, tracker=None, override: str | None = None) -> EpisodeResult:
    """One closed-loop episode of ``policy`` on ``env`` (a ``wasd_sim.env.LiberoEnv``).
    ``override``: one of ``OVERRIDES`` (a diagnostic; see the module docstring) or None."""
    from wasd_sim.experts import ROT_GAIN
    from wasd_sim.geometry import DOWN, GeometryTracker, approach_axis, tilt_deg, untilt_rotvec, yaw_carried_axis

    action_filter = resolve_override(override)

    max_steps = int(max_steps or env.max_steps)
    t_ep = time.perf_counter()
    obs = env.reset_to_init_state(episode)
    policy.reset()
    if action_filter is not None:
        action_filter.reset()
    tracker = tracker or GeometryTracker()
    tracker.reset(env)
    tracker.step(env)  # the state after the wait steps
    quat0 = obs.get("robot0_eef_quat")
    axis0 = approach_axis(quat0) if quat0 is not None else None
    max_tilt = 0.0
    stats = _PolicyStats()
    actions = []
    commands = []  # the policy's LIBERO-convention actions before any override (chatter counts)
    success = False
    error = None
    steps = 0
    try:
        while steps < max_steps:
            img = env.image(obs)
            t0 = time.perf_counter()
            a, s = policy.act(img, env.instruction, step=steps,
                              **proprio_kwargs(policy, lambda: obs["robot0_gripper_qpos"]))
            a32 = stats.add((time.perf_counter() - t0) * 1e3, a, s)
            if record_actions:
                actions.append(a32.tolist())
            executed = libero_action(a32)
            commands.append(executed.copy())
            if action_filter is not None:
                executed = action_filter(executed)
            elif override is not None and axis0 is not None:
                q = obs["robot0_eef_quat"]
                target = DOWN if override == "hold-tilt" else yaw_carried_axis(quat0, q)
                executed[3:5] = np.clip(ROT_GAIN * untilt_rotvec(target, q)[:2], -1.0, 1.0)
            obs, _r, done, _info = env.step(executed)
            steps += 1
            tracker.step(env)
            if axis0 is not None:
                max_tilt = max(max_tilt, float(tilt_deg(axis0, obs["robot0_eef_quat"])))
            if done:
                success = True
                break
    except Exception as e:  # OpenVLA's eval: an exception ends the episode, scored by the last done
        error = f"{type(e).__name__}: {e}"
        success = bool(getattr(env, "done", False))
    mins = tracker.episode_min()
    z_reversals, gripper_flips, _ = chatter_counts(commands)
    rec = {
        "format": FORMAT,
        "suite": env.suite,
        "task": int(env.task_id),
        "task_name": env.task.name,
        "instruction": env.instruction,
        "episode": int(episode),
        "init_state": int(episode % env.n_init_states),
        "env_seed": int(env.seed * 100003 + episode) if getattr(env, "reseed_per_episode", True) else int(env.seed),
        "max_steps": max_steps,
        **info.as_record(),
        "lossless": bool(policy.is_lossless),
        "executed_action_override": override,
        "policy_z_reversals": z_reversals,
        "policy_gripper_flips": gripper_flips,
        "success": bool(success),
        "steps": steps,
        "error": error,
        "min_finger_object_m": _finite(mins.get("finger_object")),
        "min_finger_receptacle_m": _finite(mins.get("finger_receptacle")),
        "min_object_receptacle_m": _finite(mins.get("object_receptacle")),
        # largest angle between the gripper's approach axis and its direction after the wait steps
        "max_gripper_tilt_deg": round(max_tilt, 3) if axis0 is not None else None,
        **stats.as_record(),
        "episode_wall_s": time.perf_counter() - t_ep,
    }
    return EpisodeResult(rec, actions)


def plan(suites, task_specs, episode_ids, shard=(0, 1), n_tasks=None):
    """(suite, task, episode) groups in a fixed order, filtered to the shard."""
    groups = []
    for suite in suites:
        tasks = parse_ids(task_specs, n_tasks(suite) if n_tasks else None)
        for t in tasks:
            for e in episode_ids:
                groups.append((suite, t, e))
    i, n = shard
    return [g for k, g in enumerate(groups) if k % n == i]


def _n_tasks(suite):
    from wasd_sim.env import get_suite

    return get_suite(suite).n_tasks


def prepare_run(a, argv, override):
    """What the local and the Ray paths share before running: the shard, the configs (unique
    ids), the planned (suite, task, episode) groups, the output file (its torn tail dropped, and
    refused when it holds episodes of another executed-action override), the keys already in it,
    and the command line recorded with every record."""
    shard = parse_shard(a.shard)
    infos = [load_config(c) for c in a.configs]
    ids = [i.id for i in infos]
    if len(set(ids)) != len(ids):
        raise SystemExit(f"config ids (file stems) must be unique: {ids}")
    groups = plan(a.suites, a.tasks, parse_ids(a.episodes), shard, _n_tasks)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    repair_tail(out)
    existing = read_records(out)
    mixed = sorted({str(r.get("executed_action_override")) for r in existing} - {str(override)})
    if mixed:
        raise SystemExit(f"{out} holds episodes run with executed_action_override = {', '.join(mixed)}, "
                         f"this run uses {override}: write to another file")
    done = {episode_key(r) for r in existing}
    command = " ".join(shlex.quote(x) for x in [Path(sys.executable).name, "-m", "wasd_eval.run", *(argv or sys.argv[1:])])
    return shard, infos, groups, out, done, command


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suites", nargs="+", default=["libero_spatial"])
    p.add_argument("--tasks", default="all", help="task ids per suite: 'all', '0-9', '0,3'")
    p.add_argument("--episodes", default="25-29,45-49",
                   help="episode ids (init states), e.g. '30-39'; default: the validation split 25-29,45-49 "
                        "(the bundled models' demonstrations came from 0-19, 20-24 are reserved, 30-44 is the test split)")
    p.add_argument("--configs", nargs="+", required=True, help="wasd TOML configs")
    p.add_argument("--out", required=True, help="JSONL file (appended; resumable)")
    p.add_argument("--max-steps", type=int, default=None, help="override the suite's max_steps")
    p.add_argument("--shard", default="0/1", help="i/n: run every n-th (suite, task, episode)")
    p.add_argument("--seed", type=int, default=0, help="env seed (reseeded per episode)")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--slow-render", action="store_true", help="LIBERO's default render quality")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--diagnostic-hold-tilt", nargs="?", const="down", default=None, choices=("down", "start"),
                   help="diagnostic: the executed roll/pitch rates come from the expert's controller that "
                   "turns the gripper's approach axis straight down ('down', the default) or to its start "
                   "direction carried by the yaw ('start'); the policy drives the rest; recorded per "
                   "episode, not the policy's own success")
    p.add_argument("--diagnostic-action-filter", default=None, metavar="grip=K,xyz=A,close_hold=N",
                   help="diagnostic: gripper hysteresis (switch after K consecutive requests), a moving "
                   "average (new action's weight A) of the executed translation, and a still, closed hold of "
                   "N steps whenever the gripper closes; recorded per episode as the override "
                   "filter:grip=K,xyz=A[,close_hold=N]")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the grid on Ray (wasd_eval.ray_runner): on a local Ray instance started for "
                   "the run, or on the cluster at ADDRESS (host:port of `ray start --head`, or 'auto')")
    from . import ray_runner

    p.add_argument("--policy-server", nargs="+", default=None, metavar="URL",
                   help="a running `wasd serve` per config (in --configs order) decodes instead of an "
                        "in-process policy; each episode is its own server session (wasd_eval/remote.py)")
    ray_runner.add_arguments(p)
    a = p.parse_args(argv)
    override = {None: None, "down": "hold-tilt", "start": "hold-start-tilt"}[a.diagnostic_hold_tilt]
    if a.diagnostic_action_filter is not None:
        if override is not None:
            p.error("--diagnostic-action-filter and --diagnostic-hold-tilt are exclusive")
        try:
            override = ActionFilter.parse(a.diagnostic_action_filter).name
        except ValueError as e:
            p.error(str(e))
    if a.ray is not None:
        return ray_runner.run_ray(a, argv, override)

    import wasd
    from tqdm import tqdm
    from wasd_sim.env import make_env

    shard, infos, groups, out, done, command = prepare_run(a, argv, override)
    servers = remote.policy_servers(a.policy_server, infos)
    policies = {i.id: remote.RemotePolicy(servers[i.id], expect_name=i.name) if i.id in servers
                else wasd.Policy.from_config(str(i.path)) for i in infos}

    todo = []  # (suite, task, episode, config)
    for (s, t, e) in groups:
        for i in infos:
            # the max_steps key is known only once the env exists; None = the suite's default
            key_ms = a.max_steps
            if key_ms is None:
                from wasd_sim.env import MAX_STEPS

                key_ms = MAX_STEPS[s]
            if (s, t, e, i.id, key_ms) not in done:
                todo.append((s, t, e, i))
    skipped = len(groups) * len(infos) - len(todo)
    print(f"[wasd-eval] {len(groups)} episodes x {len(infos)} configs in shard {a.shard}: "
          f"{len(todo)} to run, {skipped} already in {out}", file=sys.stderr)
    env = None
    bar = tqdm(total=len(todo), disable=a.no_progress, unit="ep", dynamic_ncols=True, smoothing=0.1)
    n_succ = 0
    try:
        with open(out, "a", encoding="utf-8") as f:
            for (s, t, e, info) in todo:
                # One wrapper per task; it rebuilds its LIBERO env before every episode after the
                # first (wasd_sim.env.LiberoEnv.fresh_env_per_episode: LIBERO carries state across
                # resets, so a reused env would make an episode's outcome depend on the shard
                # layout and on where a resumed run restarts). Costs ~5 s per episode.
                if env is None or (env.suite, env.task_id) != (s, t):
                    if env is not None:
                        env.close()
                    env = make_env(s, t, resolution=a.resolution, fast_render=not a.slow_render, seed=a.seed)
                r = run_episode(env, policies[info.id], info, e, a.max_steps, override=override).record
                r["command"] = command
                r["shard"] = a.shard
                r["policy_server"] = servers.get(info.id)
                r["host"] = platform.node()
                r["wasd_py"] = getattr(wasd, "__version__", None)
                r["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
                f.write(json.dumps(r, separators=(",", ":")) + "\n")
                f.flush()
                os.fsync(f.fileno())
                n_succ += r["success"]
                bar.set_postfix_str(f"{s} t{t} e{e} {info.id}: {'ok' if r['success'] else 'fail'} "
                                    f"({r['steps']} steps, L={r['accepted_length']:.2f})")
                bar.update(1)
    finally:
        bar.close()
        if env is not None:
            env.close()
    print(f"[wasd-eval] done: {len(todo)} episodes run, {n_succ} successes -> {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # skip robosuite's EGL teardown noise at interpreter exit

#!/usr/bin/env python3
"""Records whole closed-loop episodes as a `wasd bench` observation set: every frame a policy saw
(the image as it was given to `policy.act`, its instruction, step and gripper state) while it ran
LIBERO episodes, in order, so that `wasd bench --episodes` can replay them as episodes. For
benchmarking what depends on consecutive frames (prefill drafting, KERV / HeiSD history); the
bundled fixtures/observations sets hold three far-apart frames per demo instead.

    .venv-sim/bin/python scripts/record_episode_observations.py --config configs/libero-object-ar.toml \\
        --suite libero_object --tasks 0,3,6 --episode 25 --max-frames 120 --out runs/episode-frames

Default episode: init state 25 (validation split). Deterministic: the same config, tasks and
episode give the same frames. Needs the closed-loop environment (./scripts/setup-sim.sh).
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from record_libero_observations import write_png  # noqa: E402


class FrameRecorder:
    """Wraps a policy; keeps every observation it is asked to act on (up to `limit`)."""

    def __init__(self, policy, limit):
        self.policy, self.limit, self.frames = policy, limit, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def act(self, img, instruction, step=0, **kw):
        if len(self.frames) < self.limit:
            proprio = kw.get("proprio")
            self.frames.append((np.array(img, dtype=np.uint8), instruction, int(step),
                                None if proprio is None else [float(v) for v in np.asarray(proprio, np.float32)]))
        return self.policy.act(img, instruction, step=step, **kw)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="the wasd config that drives the episodes")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default="0,3,6")
    p.add_argument("--episode", type=int, default=25, help="init state (default 25: validation split)")
    p.add_argument("--max-frames", type=int, default=120, help="frames kept per episode (from its start)")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    if 20 <= a.episode <= 24:
        raise SystemExit("init states 20-24 are reserved")
    import wasd
    from wasd_eval.configs import load_config
    from wasd_eval.run import run_episode
    from wasd_sim.env import make_env

    info = load_config(a.config)
    policy = wasd.Policy.from_config(a.config)
    a.out.mkdir(parents=True, exist_ok=True)
    entries = []
    for task in [int(t) for t in a.tasks.split(",")]:
        env = make_env(a.suite, task, resolution=256, fast_render=True, seed=0)
        rec = FrameRecorder(policy, a.max_frames)
        r = run_episode(env, rec, info, a.episode, max_steps=a.max_frames).record
        env.close()
        for img, instr, step, proprio in rec.frames:
            name = f"task{task:02d}_ep{a.episode}_{step:03d}.png"
            write_png(a.out / name, img)
            e = {"image": name, "instruction": instr, "step": step}
            if proprio is not None:
                e["proprio"] = proprio
            entries.append(e)
        print(f"task {task}: {len(rec.frames)} frames (success within them: {r['success']})", flush=True)
    (a.out / "observations.json").write_text(json.dumps({
        "format": "wasd-observations/1",
        "source": f"closed-loop episodes of {Path(a.config).name} on {a.suite} tasks {a.tasks}, init state "
                  f"{a.episode}, first {a.max_frames} steps; regenerate with scripts/record_episode_observations.py",
        "observations": entries}, indent=1))
    print(f"{len(entries)} observations -> {a.out}")


if __name__ == "__main__":
    main()

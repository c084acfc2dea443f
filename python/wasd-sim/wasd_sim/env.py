"""LIBERO environments with OpenVLA's evaluation conventions, tuned for CPU rendering.

Conventions (docs/specs/interfaces.md section 4):
- ``OffScreenRenderEnv`` with a 256x256 ``agentview`` camera only (the policy's camera);
- each episode starts from the suite's fixed init state ``initial_states[episode_idx]``;
- 10 wait steps with ``[0,0,0,0,0,0,-1]`` while objects settle;
- ``max_steps`` per suite (spatial 220, object 280, ...), counted after the wait steps;
- the policy image is ``obs["agentview_image"][::-1, ::-1]`` (rotated by 180 degrees).

Fast rendering: the default 4096^2 shadow map and multisampling dominate llvmpipe render time.
``fast_render=True`` sets ``offsamples=0``, a small shadow map and turns reflections off before the
MuJoCo render context is created (the image differs only in aliasing / shadow softness).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

# Environment must be set before mujoco / robosuite / libero are imported.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

_REPO_ROOT = Path(__file__).resolve().parents[3]
if (_REPO_ROOT / "python" / "wasd-sim").is_dir():  # editable install inside the repository
    DEFAULT_CONFIG_DIR = _REPO_ROOT / ".libero-config"
else:
    DEFAULT_CONFIG_DIR = Path.home() / ".cache" / "wasd-sim" / "libero-config"
os.environ.setdefault("LIBERO_CONFIG_PATH", str(DEFAULT_CONFIG_DIR))
Path(os.environ["LIBERO_CONFIG_PATH"]).mkdir(parents=True, exist_ok=True)

import numpy as np  # noqa: E402

MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
NUM_STEPS_WAIT = 10
DUMMY_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
CAMERA = "agentview"

# Render quality used when fast_render=True.
FAST_RENDER = {"offsamples": 0, "shadowsize": 1024, "reflection": False}

_render_patch = {"enabled": False, "settings": dict(FAST_RENDER)}


def _install_render_patch():
    """Patch robosuite's MjRenderContext so every (re)created context uses cheap settings.

    LIBERO envs use ``hard_reset=True``: every ``reset()`` rebuilds the model and its render
    context, so the settings must be applied at context creation, not once.
    """
    import mujoco
    from robosuite.utils import binding_utils as bu

    if getattr(bu.MjRenderContext, "_wasd_patched", False):
        return
    orig = bu.MjRenderContext._set_mujoco_context_and_buffers

    def _patched(self):
        if _render_patch["enabled"]:
            s = _render_patch["settings"]
            q = self.model._model.vis.quality
            q.offsamples = int(s["offsamples"])
            q.shadowsize = int(s["shadowsize"])
            self.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1 if s["reflection"] else 0
        orig(self)

    bu.MjRenderContext._set_mujoco_context_and_buffers = _patched
    bu.MjRenderContext._wasd_patched = True


def get_suite(suite: str):
    from libero.libero import benchmark

    return benchmark.get_benchmark_dict()[suite]()


def rotate180(img: np.ndarray) -> np.ndarray:
    """OpenVLA's LIBERO image convention: ``img[::-1, ::-1]`` (contiguous copy)."""
    return np.ascontiguousarray(img[::-1, ::-1])


def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    """Resize an HxWx3 uint8 image to size x size (area interpolation when shrinking)."""
    if img.shape[0] == size and img.shape[1] == size:
        return img
    import cv2

    interp = cv2.INTER_AREA if size < img.shape[0] else cv2.INTER_LANCZOS4
    return cv2.resize(img, (size, size), interpolation=interp)


@dataclass
class LiberoEnv:
    """One LIBERO task with OpenVLA's conventions.

    ``reset_to_init_state(i)`` -> obs after the wait steps; ``step(a)`` -> (obs, reward, done, info).
    ``image(obs)`` gives the rotated agentview image. ``steps`` counts policy steps (wait steps
    excluded); ``truncated`` becomes True at ``max_steps``.
    """

    suite: str
    task_id: int
    resolution: int = 256
    fast_render: bool = True
    render: bool = True
    seed: int = 0
    max_steps: int | None = None
    num_steps_wait: int = NUM_STEPS_WAIT
    reseed_per_episode: bool = True
    fresh_env_per_episode: bool = True
    env: object = field(init=False, repr=False)

    def __post_init__(self):
        from libero.libero import get_libero_path

        self.benchmark = get_suite(self.suite)
        self.task = self.benchmark.get_task(self.task_id)
        self.instruction = self.task.language
        self.init_states = self.benchmark.get_task_init_states(self.task_id)
        self.bddl_file = os.path.join(
            get_libero_path("bddl_files"), self.task.problem_folder, self.task.bddl_file
        )
        if self.max_steps is None:
            self.max_steps = MAX_STEPS[self.suite]
        self.builds = 0
        self._build()
        self.steps = 0
        self.done = False

    def _build(self):
        """Construct the LIBERO env (~5 s on the dev VM); ``builds`` counts how often."""
        from libero.libero.envs import OffScreenRenderEnv

        _install_render_patch()
        _render_patch["enabled"] = bool(self.fast_render)  # global: set per build
        kwargs = dict(
            bddl_file_name=self.bddl_file,
            camera_heights=self.resolution,
            camera_widths=self.resolution,
            camera_names=[CAMERA],
        )
        if not self.render:
            kwargs.update(use_camera_obs=False, has_offscreen_renderer=False)
            from libero.libero.envs.env_wrapper import ControlEnv

            self.env = ControlEnv(**kwargs)
        else:
            self.env = OffScreenRenderEnv(**kwargs)
        self.env.seed(self.seed)
        self.builds += 1
        self._used = False

    # ---- simulator access -------------------------------------------------------------
    @property
    def raw(self):
        """The robosuite/LIBERO problem env (``env.env``)."""
        return self.env.env

    @property
    def sim(self):
        return self.env.env.sim

    @property
    def obj_of_interest(self):
        return list(self.env.env.obj_of_interest)

    @property
    def n_init_states(self) -> int:
        return len(self.init_states)

    # ---- episode ----------------------------------------------------------------------
    def reset_to_init_state(self, episode_idx: int, wait: bool = True):
        """Reset, load ``init_states[episode_idx]``, run the wait steps; returns the observation.

        LIBERO re-samples the *fixture* placements (cabinet, stove, ...; they are in the model XML,
        not in the init state) from the global NumPy RNG on every hard reset. OpenVLA seeds once
        (``env.seed(0)``) and runs episodes in order, so fixture placement depends on how many
        resets came before. With ``reseed_per_episode=True`` (default) the RNG is seeded with
        ``seed * 100003 + episode_idx`` before each reset, so an episode is reproducible on its own
        (needed for resumable / sharded runs); ``False`` keeps OpenVLA's single seeding.
        Reseeding is not enough on its own: a reused env's hard reset does not place the fixtures
        as a fresh env's does (measured on LIBERO-Spatial task 4: init state 46's wooden cabinet
        and stove stood up to 1.2 cm elsewhere after init state 45 had been reset in the same env,
        and the episodes diverged from there; task 0, without movable fixtures, was unaffected:
        ``git show 30ba686:results/suite-ar-spatial/fixture_placement.py``). So with ``fresh_env_per_episode=True``
        (default) an env that has run an episode is closed and rebuilt first (~5 s): every episode
        starts from a just-constructed env, and its outcome does not depend on the episodes before
        it (sharded, resumed and reordered runs agree). ``False`` keeps the old reuse (faster,
        order-dependent).
        """
        if self.fresh_env_per_episode and self._used:
            self.close()
            self._build()
        self._used = True
        if self.reseed_per_episode:
            self.env.seed(self.seed * 100003 + int(episode_idx))
        self.env.reset()
        obs = self.env.set_init_state(self.init_states[episode_idx % len(self.init_states)])
        self.steps = 0
        self.done = False
        if wait:
            for _ in range(self.num_steps_wait):
                obs, _, _, _ = self.env.step(DUMMY_ACTION)
        self.last_obs = obs
        return obs

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        obs, reward, done, info = self.env.step(action)
        self.steps += 1
        self.done = bool(done)
        self.last_obs = obs
        info = dict(info)
        info["success"] = bool(done)
        info["truncated"] = self.truncated
        return obs, reward, done, info

    @property
    def truncated(self) -> bool:
        return self.steps >= self.max_steps

    def check_success(self) -> bool:
        return bool(self.env.check_success())

    def image(self, obs=None) -> np.ndarray:
        obs = self.last_obs if obs is None else obs
        return rotate180(obs[CAMERA + "_image"])

    def close(self):
        try:
            self.env.close()
        except Exception:
            pass


def make_env(suite: str, task_id: int, **kwargs) -> LiberoEnv:
    return LiberoEnv(suite=suite, task_id=task_id, **kwargs)


def _bench(argv=None):
    """python -m wasd_sim.env --suite libero_spatial --task 0 [--slow]: time build/reset/step."""
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--slow", action="store_true", help="default render quality")
    p.add_argument("--save", default=None, help="save the first image as .png")
    a = p.parse_args(argv)
    t = time.time()
    env = make_env(a.suite, a.task, fast_render=not a.slow)
    t_build = time.time() - t
    t = time.time()
    obs = env.reset_to_init_state(0)
    t_reset = time.time() - t
    if a.save:
        import cv2

        cv2.imwrite(a.save, env.image(obs)[:, :, ::-1])
    t = time.time()
    for _ in range(a.steps):
        env.step(np.zeros(7))
    t_step = (time.time() - t) / a.steps
    print(
        f"build {t_build:.2f}s reset+init+wait {t_reset:.2f}s step+render {t_step * 1000:.1f}ms "
        f"fast_render={not a.slow}"
    )


if __name__ == "__main__":
    _bench()
    import sys

    sys.stdout.flush()
    os._exit(0)  # skip robosuite's EGL teardown noise at interpreter exit

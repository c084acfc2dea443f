"""Scripted experts for LIBERO-Goal tasks that are not pick-and-place (privileged state).

``StoveKnobExpert`` (``turn_on_the_stove``): LIBERO's flat stove is on when its knob (hinge
``flat_stove_1_button`` about +z) is turned past 0.5 rad. The expert keeps the gripper closed and
pointing down, goes beside the knob's lever tip (geom ``flat_stove_1_g22``) on the clockwise side,
3 cm off, at z 0.935 (lower, the fingers rest on the stove top), and pushes it 6 cm along the
counterclockwise tangent; a push that stalls (20 steps without reaching its end) re-plans from the
lever's new position. 20/20 on init states 0-19 (``fixtures/libero/expert_success_goal.md``).

Same interface as ``wasd_sim.experts.WaypointExpert`` for episodes and collection: ``reset(env)``,
``act(env, obs)``, ``phase.name``, ``clean_action`` (the label: the executed action adds the xyz
noise), and the grasp summary fields ``run_episode`` reports. Only executed-action xyz noise
(independent draws) is supported; the imitation-learning options of ``WaypointExpert`` are refused.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from . import geometry as G
from .experts import GAIN, ROT_GAIN, _rotvec

KNOB_JOINT = "flat_stove_1_button"
LEVER_GEOM = "flat_stove_1_g22"


@dataclass(frozen=True)
class _Phase:
    name: str
    grip: float = 1.0  # closed: the fingers push as one block


class StoveKnobExpert:
    """Turns LIBERO-Goal's stove knob on by pushing its lever sideways (see the module doc)."""

    PHASES = (_Phase("above"), _Phase("beside"), _Phase("push"), _Phase("retreat"))
    SIDE, PUSH, Z, CLEAR, TOL, STALL, CYCLES = 0.03, 0.06, 0.935, 0.06, 0.01, 20, 4

    def __init__(self, suite: str, task_name: str, noise: float = 0.0, seed: int = 0, variant: str = "default",
                 rot_noise: float = 0.0, noise_rho: float = 0.0, grip_noise: float = 0.0, labeler: bool = False,
                 **_unused_without_those):
        if suite != "libero_goal" or task_name != "turn_on_the_stove":
            raise ValueError(f"StoveKnobExpert is for libero_goal turn_on_the_stove, not {suite} {task_name}")
        asked = {"variant": variant != "default", "rot_noise": rot_noise > 0, "noise_rho": noise_rho > 0,
                 "grip_noise": grip_noise > 0, "labeler": labeler}
        if any(asked.values()):
            raise ValueError("StoveKnobExpert supports only independent xyz noise, not "
                             + ", ".join(k for k, v in asked.items() if v))
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.grasp_off, self.yaw, self.grasp_clearance = (0.0, 0.0), 0.0, float("nan")
        self.clean_action = np.zeros(7)

    def reset(self, env):
        m, d = env.sim.model._model, env.sim.data._data
        self.m, self.d = m, d
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, G.GRIP_SITE)
        self.joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, KNOB_JOINT)
        self.lever = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, LEVER_GEOM)
        if self.joint < 0 or self.lever < 0:
            raise ValueError(f"this scene has no {KNOB_JOINT} joint / {LEVER_GEOM} geom")
        self.R0 = d.site_xmat[self.site].reshape(3, 3).copy()
        self.cycle = 0
        self._plan()

    @property
    def phase(self) -> _Phase:
        return self.PHASES[self.phase_i]

    def _plan(self):
        """Waypoints from the lever's current position: above and beside its tip, then pushed."""
        axis = self.d.xanchor[self.joint][:2]
        tip = self.d.geom_xpos[self.lever].copy()
        r = tip[:2] - axis
        r /= np.linalg.norm(r)
        tangent = np.array([-r[1], r[0]])  # counterclockwise about +z: the knob's "on" direction
        beside = np.array([*(tip[:2] - tangent * self.SIDE), self.Z])
        end = np.array([*(tip[:2] + tangent * self.PUSH), self.Z])
        self.waypoints = [beside + [0, 0, self.CLEAR], beside, end, end + [0, 0, self.CLEAR]]
        self.phase_i, self.phase_t = 0, 0

    def act(self, env, obs=None) -> np.ndarray:
        err = self.waypoints[self.phase_i] - self.d.site_xpos[self.site]
        self.phase_t += 1
        stalled = self.phase.name == "push" and self.phase_t > self.STALL
        if np.linalg.norm(err) < self.TOL or stalled:
            if not stalled and self.phase_i + 1 < len(self.PHASES):
                self.phase_i, self.phase_t = self.phase_i + 1, 0
            elif self.cycle + 1 < self.CYCLES:  # a stalled push, or a push done and the knob still off
                self.cycle += 1
                self._plan()
            err = self.waypoints[self.phase_i] - self.d.site_xpos[self.site]
        R = self.d.site_xmat[self.site].reshape(3, 3)
        a = np.zeros(7)
        a[:3] = np.clip(err * GAIN, -1, 1)
        a[3:6] = np.clip(_rotvec(self.R0 @ R.T) * ROT_GAIN, -1, 1)
        a[6] = self.phase.grip
        self.clean_action = a.copy()
        if self.noise > 0:
            a[:3] = np.clip(a[:3] + self.rng.normal(0, self.noise, 3), -1, 1)
        return a

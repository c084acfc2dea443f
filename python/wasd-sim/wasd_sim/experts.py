"""Scripted waypoint experts for LIBERO-Object and LIBERO-Spatial (privileged simulator state).

Recipe (docs/notes/simulation.md): proportional position rule
``a[:3] = clip((target - eef) / 0.05 * 1.5, -1, 1)``, orientation held at the start orientation,
gripper -1 open / +1 close; phases above -> descend -> close -> lift -> carry -> lower -> open ->
retreat. A phase advances when the position error is small or its step budget runs out.
Object/receptacle geometry comes from the world AABB of their collision geoms. Bowls are wider
than the gripper: the expert pinches the rim wall.

Approach paths: the grasp pose (offset from the object centre, yaw 0 or 90 deg) is chosen among a
few candidates by the clearance between the gripper's collision box, swept vertically down to the
grasp point, and the AABBs of all other objects/fixtures (neighbouring bottles, the cookie box,
the ramekin, the cabinet). Ties go to the robot side. Carrying and lowering are closed loop on the
carried object's live pose (bowls that tilt or slip in the grasp are still centred: LIBERO's On()
wants the body origins within 3 cm); lowering ends at contact with the receptacle. Task-specific
plans (``plan_for``): "bowl in the top drawer" uses a fixed robot-side rim pinch with fingers
along x and a short straight lift before carrying.

Running episodes and the CLI that measures the experts' success live in
``wasd_sim.expert_episodes``; ``python -m wasd_sim.experts ...`` still runs that CLI:

    python -m wasd_sim.experts --suite libero_object --episodes 3 \
        --out fixtures/libero/expert_success.json
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field

import numpy as np

from . import env as E  # sets MUJOCO_GL / LIBERO_CONFIG_PATH before mujoco is imported
from . import geometry as G

import mujoco  # noqa: E402

GAIN = 1.5 / 0.05
ROT_GAIN = 1.0 / 0.5


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    c = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    ang = np.arccos(c)
    if ang < 1e-6:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(v)
    if s < 1e-9:  # angle ~ pi
        w, V = np.linalg.eigh((R + np.eye(3)) / 2)
        return V[:, -1] * ang
    return v / s * ang


@dataclass
class Phase:
    name: str
    grip: float  # -1 open, +1 close
    budget: int
    tol: float = 0.01
    hold: int = 0  # minimum steps (for close/open)


@dataclass
class TaskPlan:
    """Per-task knobs of the expert (defaults work for most tasks)."""

    kind: str = "object"  # "object" (LIBERO-Object items) or "bowl" (LIBERO-Spatial bowl rim)
    rim_side: float = -1.0  # bowls: pinch the rim at centre + rim_side * (0, r, 0)
    rim_offset: float = 0.045  # bowls: |y offset| of the pinch point from the centre
    grasp_depth: float = 0.025  # grasp this far below the object's top
    approach_clear: float = 0.08  # pre-grasp height above the grasp point
    via: list = field(default_factory=list)  # extra waypoints (absolute xyz) before "above"
    carry_clear: float = 0.06  # carried object's bottom this far above the receptacle top
    place_drop: float = 0.01  # release with the object's bottom this far above the receptacle top
    lift_first: float = 0.0  # lift straight up by this much after closing, before carrying
    backout: tuple | None = None  # (dx, dy, dz) move relative to the grasp before lifting
    grasp: tuple | None = None  # fixed (dx, dy, yaw) grasp offset from the object centre
    release_on_contact: bool = True  # end "lower" when the object touches the receptacle
    # objects: grasp points tried along the object's long side, as fractions of its length from
    # the centre (the clearance score chooses among them); (0.0,) for cans, which slip off-centre
    grasp_offsets: tuple = (0.0, 0.2, -0.2, 0.35, -0.35)
    place_offset: tuple = (0.0, 0.0)  # (dx, dy) from the receptacle's centre where the object goes


def _ou_step(state: np.ndarray, rho: float, std: float, rng: np.random.Generator) -> np.ndarray:
    """One step of an Ornstein-Uhlenbeck process of stationary std STD and step correlation RHO
    (0: independent draws, exactly ``rng.normal(0, std, n)``)."""
    return rho * state + np.sqrt(1 - rho * rho) * rng.normal(0, std, state.shape)


def plan_for(suite: str, task_name: str) -> TaskPlan:
    if suite == "libero_goal":
        return _goal_plan(task_name)
    if suite != "libero_spatial":
        return TaskPlan(kind="object")
    p = TaskPlan(kind="bowl", grasp_depth=0.02, place_drop=0.005)
    if "top_drawer" in task_name:
        # The bowl sits in the open top drawer: pinch the front (robot-side, -y) rim, lift a little
        # and pull the bowl out towards the robot before lifting it clear of the cabinet.
        p.rim_side = -1.0
        p.approach_clear = 0.05
        p.grasp_depth = 0.02
        p.backout = (0.0, 0.0, 0.03)
        # fingers along x, pinching the robot-side rim: every vertical sweep touches the cabinet's
        # AABB here, so the clearance score cannot choose; this one worked on every init state tried
        p.grasp = (-p.rim_offset, 0.0, np.pi / 2)
    elif "on_the_ramekin" in task_name:
        p.grasp_depth = 0.025
    elif "on_the_wooden_cabinet" in task_name:
        p.grasp_depth = 0.02
    return p


def _goal_plan(task_name: str) -> TaskPlan:
    """LIBERO-Goal's pick-and-place tasks (the bowl, the cream cheese, the wine bottle); the
    stove's knob, the middle drawer, the plate push and the top drawer + bowl have their own
    experts (``expert_for``)."""
    if task_name.startswith(("put_the_bowl", "put_the_black_bowl")):
        p = TaskPlan(kind="bowl", grasp_depth=0.02, place_drop=0.005)
        if "on_the_plate" in task_name:
            # pinch the -x rim with the fingers along x: the clearance score's other choice (the
            # -y rim, fingers along y) stalls the arm short of the plate on half the init states
            p.grasp = (-p.rim_offset, 0.0, np.pi / 2)
        return p
    if task_name.startswith(("put_the_cream_cheese", "put_the_wine_bottle")):
        return TaskPlan(kind="object")
    raise NotImplementedError(f"libero_goal task {task_name!r}: no scripted expert yet")


def expert_for(suite: str, task_name: str, **kw):
    """The scripted expert of a task: ``WaypointExpert`` (pick and place), or for the LIBERO-Goal
    tasks in ``wasd_sim.goal_experts.EXPERTS`` (the stove knob, the middle drawer, the plate
    push, the top drawer + bowl) their own, and for LIBERO-10 ``wasd_sim.long_experts.EXPERTS``
    (two steps in one episode)."""
    if suite == "libero_goal":
        from .goal_experts import EXPERTS

        if task_name in EXPERTS:
            return EXPERTS[task_name](suite, task_name, **kw)
    if suite == "libero_10":
        from .long_experts import EXPERTS

        if task_name not in EXPERTS:
            raise NotImplementedError(f"libero_10 task {task_name!r}: no scripted expert yet")
        return EXPERTS[task_name](suite, task_name, **kw)
    return WaypointExpert(suite, task_name, **kw)


class WaypointExpert:
    """Closed-loop scripted expert. ``reset(env)`` after the env reset, then ``act(env, obs)``."""

    PHASES = [
        Phase("via", -1, 80, 0.02),
        Phase("above", -1, 80, 0.01),
        Phase("descend", -1, 50, 0.006),
        Phase("close", 1, 15, 1.0, hold=15),
        Phase("backout", 1, 30, 0.01),
        Phase("lift", 1, 50, 0.02),
        Phase("carry", 1, 80, 0.02),
        Phase("lower", 1, 40, 0.01),
        Phase("open", -1, 10, 1.0, hold=10),
        Phase("retreat", -1, 10_000, 0.0),
    ]

    # ``variant="settle"`` (an imitation-learning experiment, not the default): the close/open
    # holds end as soon as the fingers stop moving (>= SETTLE_MIN steps, aperture change below
    # SETTLE_EPS for 2 steps) instead of after a fixed count, so that a single-frame policy does
    # not see ~6 identical "fingers closed, arm still" frames before the lift; and the descent
    # to the grasp point is capped at DESCEND_SPEED, which gives more frames near the grasp height.
    #
    # ``variant="press"`` (same status): the close starts while the gripper is still a random
    # height in [PRESS_MIN, PRESS_MAX] above the grasp point (drawn per episode) and the descent to
    # the grasp point goes on while the fingers close, so the position labels near the grasp depend
    # on where the gripper is, not on whether the fingers have started closing: a policy that
    # closes a little early still sees "keep descending" labels for the states it reaches.
    VARIANTS = ("default", "settle", "press")
    SETTLE_MIN, SETTLE_EPS, DESCEND_SPEED = 4, 5e-4, 0.5
    PRESS_MIN, PRESS_MAX = 0.005, 0.025

    # ``grip_noise`` > 0 (DART for the gripper; an imitation-learning option, off by default):
    # in the close hold's steps ``grip_window`` (lo..hi inclusive; default its first half, 0..6)
    # each step starts, with this probability, a release of ``grip_release`` (lo..hi inclusive,
    # default GRIP_RELEASE) steps in which the *executed* a[6] opens (-1) while the label stays
    # "close", and the hold count waits for it (a release that ends may be followed at once by
    # another: the gripper then stays open for both). The fingers part and close again, so the
    # demos hold the states a policy reaches when its close falters (fingers part-closed around the
    # item, the hand at the grasp) labelled "keep closing". Its own random stream: the xyz and
    # rotation noise draw the same numbers with or without it. ``releases`` counts the open steps.
    GRIP_RELEASE = (1, 3)

    # ``labeler=True`` (DAgger, ``wasd_eval.dagger``): the expert labels states that somebody else
    # (a policy) visits, so its phase follows the state, not its own clock (``_follow_state``):
    # * no step budgets: a phase ends when its target is reached (close/open keep their holds);
    #   the lift ends at the carry height wherever the gripper is in xy;
    # * the descent starts wherever the gripper is over the grasp point (within CONE_XY) with the
    #   fingers open, and gives way to "above" when it drifts 2 CONE_XY off;
    # * fingers closing on the object during the approach make it a grasp ("close");
    # * fingers closed during the descent, or the object not held after the grasp, send it back
    #   to "above" (open, rise, re-approach the same grasp point), counted in ``restarts``.
    HOLD_DIST, OPEN_APERTURE, CONE_XY = 0.005, 0.07, 0.015
    APPROACH = ("via", "above", "descend")
    POST_GRASP = ("backout", "lift", "carry", "lower")

    def __init__(self, suite: str, task_name: str, noise: float = 0.0, seed: int = 0,
                 plan: TaskPlan | None = None, variant: str = "default", labeler: bool = False,
                 rot_noise: float = 0.0, rot_noise_rho: float = 0.9, noise_rho: float = 0.0,
                 grip_noise: float = 0.0, grip_release: tuple | None = None,
                 grip_window: tuple | None = None, names: tuple[str, str | None] | None = None):
        if variant not in self.VARIANTS:
            raise ValueError(f"unknown expert variant {variant!r} ({', '.join(self.VARIANTS)})")
        self.variant = variant
        self.labeler = bool(labeler)
        self.restarts = 0
        self.suite = suite
        self.task_name = task_name
        self.plan = plan or plan_for(suite, task_name)
        # (object, receptacle) to pick and place; None: the task's own (``TaskGeometry.from_env``)
        self.names = names
        self.noise = float(noise)
        # noise_rho > 0 makes the xyz noise an Ornstein-Uhlenbeck process (stationary std noise,
        # step correlation noise_rho) instead of independent draws: a persistent push the
        # controller cannot average out within a step or two, so the hand drifts off the expert's
        # path for ~1 / (1 - noise_rho) steps and the labels show it steering back (DART for the
        # translation). 0 keeps the independent draws, the same numbers as before the option.
        if noise < 0 or not 0.0 <= noise_rho < 1.0:
            raise ValueError(f"noise must be >= 0 and noise_rho in [0, 1), got {noise}, {noise_rho}")
        self.noise_rho = float(noise_rho)
        self.xyz_state = np.zeros(3)
        # rotation noise on the executed a[3:6]: an Ornstein-Uhlenbeck process (stationary std
        # rot_noise, step correlation rot_noise_rho), so the gripper's orientation wanders off by
        # several degrees and the labels show the expert turning it back (DART for orientation)
        if rot_noise < 0 or not 0.0 <= rot_noise_rho < 1.0:
            raise ValueError(f"rot_noise must be >= 0 and rot_noise_rho in [0, 1), got {rot_noise}, {rot_noise_rho}")
        self.rot_noise = float(rot_noise)
        self.rot_noise_rho = float(rot_noise_rho)
        self.rng = np.random.default_rng(seed)
        self.rot_rng = np.random.default_rng([seed, 1])  # its own stream: the xyz noise stays as without it
        self.rot_state = np.zeros(3)
        self.press_start = 0.0
        if not 0.0 <= grip_noise < 1.0:
            raise ValueError(f"grip_noise must be in [0, 1), got {grip_noise}")
        self.grip_noise = float(grip_noise)
        self.grip_release, self.grip_window = self.grip_params(grip_release, grip_window)
        self.grip_rng = np.random.default_rng([seed, 2])
        self.release_left = 0
        self.releases = 0

    @classmethod
    def grip_params(cls, grip_release=None, grip_window=None) -> tuple:
        """``(grip_release, grip_window)`` with their defaults filled in, checked: 1 <= lo <= hi for
        the release's length, 0 <= lo <= hi < the close hold for the window; ValueError otherwise."""
        hold = next(p.hold for p in cls.PHASES if p.name == "close")
        release = tuple(int(v) for v in (grip_release or cls.GRIP_RELEASE))
        window = tuple(int(v) for v in (grip_window or (0, hold // 2 - 1)))
        if not (len(release) == 2 and 1 <= release[0] <= release[1]
                and len(window) == 2 and 0 <= window[0] <= window[1] < hold):
            raise ValueError(f"grip_release must be 1 <= lo <= hi and grip_window 0 <= lo <= hi < {hold} "
                             f"(the close hold), got {grip_release}, {grip_window}")
        return release, window

    # ---- state -------------------------------------------------------------------------
    def reset(self, env):
        m, d = env.sim.model._model, env.sim.data._data
        self.m, self.d = m, d
        self.tg = G.TaskGeometry.from_env(env, self.names)
        self.site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, G.GRIP_SITE)
        self.R0 = d.site_xmat[self.site].reshape(3, 3).copy()
        self.phase_i = 0 if self.plan.via else 1
        self.phase_t = 0
        self.via_i = 0
        self.t = 0
        self.rot_state = np.zeros(3)
        self.xyz_state = np.zeros(3)
        self.release_left = 0
        self.releases = 0
        self.log = []
        self.grasp_hang = None
        self.lift_xy = None
        self.apertures = []
        self.env_raw = env.raw
        self.grip_rel = self._gripper_box_rel()
        self.obstacles = self._obstacle_boxes()
        self.obj_bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY,
                                         G.root_body_name(env, self.tg.object_name))
        self.rec_bid = -1 if self.tg.rec_body is None else mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY,
                                                                          self.tg.rec_body)
        # each finger's geoms (pad and body), for "both fingers on the object"
        self.finger_sides = [[g for g in self.tg.finger
                              if f"finger{k}_" in (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "")]
                             for k in (1, 2)]
        self._choose_grasp()
        self.Rt = G.rotz(self.yaw) @ self.R0
        if self.variant == "press":
            self.press_start = float(self.rng.uniform(self.PRESS_MIN, self.PRESS_MAX))

    def eef(self):
        return self.d.site_xpos[self.site].copy()

    def obj_box(self):
        return G.world_aabb(self.m, self.d, self.tg.obj)

    def rec_box(self):
        """The receptacle's AABB; for a region, the region's box on top of what it is on."""
        if self.tg.rec_site >= 0:
            lo, hi = G.site_box(self.m, self.d, self.tg.rec_site)
            return lo, np.maximum(hi, lo + 1e-3)
        return G.world_aabb(self.m, self.d, self.tg.rec)

    def rec_center_xy(self):
        """Where a carried bowl's origin goes: the region's centre, else the receptacle's origin."""
        if self.tg.rec_site >= 0:
            return self.d.site_xpos[self.tg.rec_site][:2].copy()
        return self.d.xpos[self.rec_bid][:2].copy()

    # ---- grasp selection -----------------------------------------------------------------
    def _gripper_box_rel(self):
        """Gripper collision geoms' AABB relative to the grip site (start orientation)."""
        m, d = self.m, self.d
        gs = [g for g in range(m.ngeom)
              if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "").startswith("gripper0_")
              and (m.geom_contype[g] or m.geom_conaffinity[g])]
        lo, hi = G.world_aabb(m, d, gs)
        e = self.eef()
        return lo - e, hi - e

    def _obstacle_boxes(self):
        raw = self.env_raw
        out = []
        for dct in (raw.objects_dict, raw.fixtures_dict):
            for name, o in dct.items():
                if name == self.tg.object_name:
                    continue
                try:
                    gs = G.collision_geoms_of_body(self.m, o.root_body)
                except KeyError:
                    continue
                for g in gs:
                    out.append(G.world_aabb(self.m, self.d, [g]))
        return out

    def _clearance(self, g, yaw):
        """Signed clearance between the gripper swept vertically down to g and the obstacles."""
        lo, hi = self.grip_rel
        corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
        w = corners @ G.rotz(yaw).T
        blo = np.array([w[:, 0].min(), w[:, 1].min(), lo[2]]) + g
        bhi = np.array([w[:, 0].max(), w[:, 1].max(), np.inf])
        bhi[:2] += g[:2]
        best = np.inf
        for olo, ohi in self.obstacles:
            sep = np.max(np.maximum(olo - bhi, blo - ohi))
            best = min(best, sep)
        return best

    def _choose_grasp(self):
        lo, hi = self.obj_box()
        c = (lo + hi) / 2
        ext = hi - lo
        p = self.plan
        z = hi[2] - min(p.grasp_depth, 0.5 * ext[2])
        cands = []  # (offset xyz from centre, yaw)
        if p.grasp is not None:
            cands = [((p.grasp[0], p.grasp[1]), p.grasp[2])]
        elif p.kind == "bowl":
            r = p.rim_offset
            cands = [((0, p.rim_side * r), 0.0), ((0, -p.rim_side * r), 0.0),
                     ((-r, 0), np.pi / 2), ((r, 0), np.pi / 2)]  # robot side (-x) first
        else:
            max_open = 0.075
            if ext[1] < max_open:
                L = ext[0]
                for s in p.grasp_offsets:
                    cands.append(((s * L, 0), 0.0))
            if ext[0] < max_open:
                L = ext[1]
                for s in p.grasp_offsets:
                    cands.append(((0, s * L), np.pi / 2))
            if not cands:
                cands = [((0, 0), 0.0)]
        scored = []
        for i, (off, yaw) in enumerate(cands):
            g = np.array([c[0] + off[0], c[1] + off[1], z])
            cl = self._clearance(g, yaw)
            scored.append((min(cl, 0.015), -i, off, yaw, cl))
        scored.sort(reverse=True)
        _, _, off, yaw, cl = scored[0]
        self.grasp_off = np.array([off[0], off[1]])
        self.yaw = yaw
        self.grasp_clearance = cl

    def grasp_point(self):
        lo, hi = self.obj_box()
        c = (lo + hi) / 2
        p = self.plan
        h = hi[2] - lo[2]
        z = hi[2] - min(p.grasp_depth, 0.5 * h)
        return np.array([c[0] + self.grasp_off[0], c[1] + self.grasp_off[1], z])

    @property
    def phase(self) -> Phase:
        return self.PHASES[self.phase_i]

    def _target(self):
        p = self.plan
        name = self.phase.name
        if name == "via":
            return np.asarray(p.via[self.via_i], float)
        if name in ("above", "descend"):
            g = self.grasp_point()
            return g + np.array([0, 0, p.approach_clear]) if name == "above" else g
        if name == "close":
            return self.grasp_point() if self.variant == "press" else self.hold_pos
        if name == "backout":
            return self.grasp_pos + np.asarray(p.backout, float)
        rlo, rhi = self.rec_box()
        rc = (rlo + rhi) / 2
        olo, ohi = self.obj_box()
        hang = self.grasp_hang
        if name != "lift":
            # closed loop on the carried object's position: put its centre over the receptacle's
            # (bowls: LIBERO's On() wants the body origins within 3 cm in xy)
            if p.kind == "bowl":
                rc[:2] = self.rec_center_xy() + (self.eef()[:2] - self.d.xpos[self.obj_bid][:2])
            else:
                rc[:2] = rc[:2] + (self.eef()[:2] - (olo[:2] + ohi[:2]) / 2)
            rc[:2] += np.asarray(p.place_offset, float)
            hang = float(self.eef()[2] - olo[2])  # live: the object may have rotated in the grasp
        carry_z = rhi[2] + hang + p.carry_clear
        carry_z = max(carry_z, self.grasp_pos[2] + 0.08)
        if name == "lift":
            return np.array([self.lift_xy[0], self.lift_xy[1], carry_z])
        if name == "carry":
            return np.array([rc[0], rc[1], carry_z])
        if name == "lower":
            return np.array([rc[0], rc[1], rhi[2] + hang + p.place_drop])
        if name == "open":
            return self.hold_pos
        return self.hold_pos + np.array([0, 0, 0.1])  # retreat

    def _advance(self):
        name = self.phase.name
        if name == "via" and self.via_i + 1 < len(self.plan.via):
            self.via_i += 1
            self.phase_t = 0
            return
        self.phase_i += 1
        self.phase_t = 0
        if self.phase.name == "backout" and self.plan.backout is None:
            self.phase_i += 1
        self._on_enter()

    def _on_enter(self):
        """What entering the current phase fixes: the hold pose of close/open, the lift's xy."""
        nm = self.phase.name
        e = self.eef()
        if nm == "close":
            if self.variant == "press":  # the close ends at the grasp point, not where it starts
                e = self.grasp_point()
            self.hold_pos = e
            self.grasp_pos = e
            lo, _ = self.obj_box()
            self.grasp_hang = float(e[2] - lo[2])
        if nm == "lift":
            self.lift_xy = e[:2].copy()
            lo, hi = self.obj_box()
            self.grasp_off_xy = e[:2] - (lo[:2] + hi[:2]) / 2
        if nm in ("open",):
            self.hold_pos = e

    def holding(self) -> bool:
        """Both fingers are on the object (surface distance below HOLD_DIST each)."""
        return all(side and G.min_distance(self.m, self.d, side, self.tg.obj, 0.05) < self.HOLD_DIST
                   for side in self.finger_sides)

    def _follow_state(self, obs):
        """Labeler mode: set the phase the state calls for (see the class comment)."""
        name = self.phase.name
        aperture = None
        if obs is not None and "robot0_gripper_qpos" in obs:
            q = np.asarray(obs["robot0_gripper_qpos"], float)
            aperture = float(q[0] - q[1])
        closing = aperture is not None and aperture < self.OPEN_APERTURE
        held = self.holding() if closing or name in self.POST_GRASP else False
        lost = name in self.POST_GRASP and not held
        if name in self.APPROACH and closing and held:
            self._set_phase("close")  # the fingers are closing on the object: finish that grasp
            return
        closed_early = name == "descend" and closing
        if lost or closed_early:
            self._set_phase("above")
            self.restarts += 1
        elif name in ("above", "descend"):
            # the approach phase is where the gripper is, not which waypoint it passed: a policy
            # may come down to the grasp point without touching the pre-grasp point exactly
            e, g = self.eef(), self.grasp_point()
            dxy = float(np.linalg.norm(e[:2] - g[:2]))
            in_cone = dxy < self.CONE_XY and e[2] - g[2] < self.plan.approach_clear + 0.01
            fingers_open = aperture is None or aperture >= self.OPEN_APERTURE
            if name == "above" and in_cone and fingers_open:
                self._set_phase("descend")
            elif name == "descend" and dxy > 2 * self.CONE_XY:
                self._set_phase("above")

    def _set_phase(self, name: str):
        self.phase_i = next(i for i, p in enumerate(self.PHASES) if p.name == name)
        self.phase_t = 0
        self._on_enter()

    def act(self, env, obs=None) -> np.ndarray:
        if self.labeler:
            self._follow_state(obs)
        ph = self.phase
        target = self._target()
        e = self.eef()
        err = target - e
        R = self.d.site_xmat[self.site].reshape(3, 3)
        rot_err = _rotvec(self.Rt @ R.T)
        if ph.hold:
            done_phase = self.phase_t >= ph.hold
            if self.variant == "settle" and obs is not None and "robot0_gripper_qpos" in obs:
                q = np.asarray(obs["robot0_gripper_qpos"], float)
                self.apertures = (self.apertures if self.phase_t else [])[-2:] + [float(q[0] - q[1])]
                ap = self.apertures
                settled = len(ap) == 3 and max(abs(ap[1] - ap[0]), abs(ap[2] - ap[1])) < self.SETTLE_EPS
                done_phase = done_phase or (self.phase_t >= self.SETTLE_MIN and settled)
        else:
            ok = np.linalg.norm(err) < ph.tol
            if ph.name == "above":
                ok = ok and np.linalg.norm(rot_err) < (0.2 if self.labeler else 0.08)
            elif ph.name == "descend":  # fingers touching the object may hold xy a little off
                ok = ok or (abs(err[2]) < ph.tol and np.linalg.norm(err[:2]) < 0.015)
                if self.variant == "press":  # start closing this high above the grasp point
                    ok = ok or (-err[2] < self.press_start and np.linalg.norm(err[:2]) < 0.015)
            elif ph.name == "lift" and self.labeler:  # a policy may head for the receptacle while lifting
                ok = ok or abs(err[2]) < ph.tol
            elif ph.name == "lower" and not ok and self.tg.rec and self.plan.release_on_contact:  # object already resting on it
                ok = G.min_distance(self.m, self.d, self.tg.obj, self.tg.rec, 0.05) < 0.002
            timed_out = self.phase_t >= ph.budget and not self.labeler  # labeler: only the state ends a phase
            done_phase = timed_out or ok
        if done_phase and ph.name != "retreat":
            self._advance()
            ph = self.phase
            target = self._target()
            err = target - e
        a = np.zeros(7)
        a[:3] = np.clip(err * GAIN, -1, 1)
        if self.variant == "settle" and ph.name == "descend":
            a[:3] = np.clip(a[:3], -self.DESCEND_SPEED, self.DESCEND_SPEED)
        a[3:6] = np.clip(rot_err * ROT_GAIN, -1, 1)
        a[6] = ph.grip
        self.clean_action = a.copy()  # the label; the executed action below may carry noise
        if self.noise > 0:  # rho 0: the state is each step's fresh draw, the independent noise
            self.xyz_state = _ou_step(self.xyz_state, self.noise_rho, self.noise, self.rng)
            a[:3] = np.clip(a[:3] + self.xyz_state, -1, 1)
        if self.rot_noise > 0:
            self.rot_state = _ou_step(self.rot_state, self.rot_noise_rho, self.rot_noise, self.rot_rng)
            if not ph.hold:  # not while closing or opening on the object
                a[3:6] = np.clip(a[3:6] + self.rot_state, -1, 1)
        if self.grip_noise > 0 and ph.name == "close":
            w0, w1 = self.grip_window
            if (self.release_left == 0 and w0 <= self.phase_t <= w1
                    and self.grip_rng.random() < self.grip_noise):
                lo, hi = self.grip_release
                self.release_left = int(self.grip_rng.integers(lo, hi + 1))
            if self.release_left > 0:
                a[6] = -1.0  # executed open; the label (clean_action) stays closed
                self.release_left -= 1
                self.releases += 1
                self.phase_t -= 1  # the hold waits for the release (+1 below)
        self.phase_t += 1
        self.t += 1
        return a


if __name__ == "__main__":
    from .expert_episodes import main

    main()
    sys.stdout.flush()
    os._exit(0)  # skip robosuite's EGL teardown noise at interpreter exit

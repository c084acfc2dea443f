"""Scripted experts for LIBERO-Goal tasks that are not pick-and-place (privileged state).

``StoveKnobExpert`` (``turn_on_the_stove``): LIBERO's flat stove is on when its knob (hinge
``flat_stove_1_button`` about +z) is turned past 0.5 rad. The expert keeps the gripper closed and
pointing down, goes beside the knob's lever tip (geom ``flat_stove_1_g22``) on the clockwise side,
3 cm off, at z 0.935 (lower, the fingers rest on the stove top), and pushes it 6 cm along the
counterclockwise tangent; a push that stalls (20 steps without reaching its end) re-plans from the
lever's new position. 20/20 on init states 0-19 (``fixtures/libero/expert_success_goal.md``).

``DrawerExpert`` (``open_the_middle_drawer_of_the_cabinet``): the wooden cabinet's drawers slide
along +y (joint ``wooden_cabinet_1_<level>_level``; LIBERO's Open() wants its position below
-0.14 of its -0.16 travel); the handle is a bar along x, 1.6 cm thick, 2 cm in front of the
drawer, and the drawer above it leaves no room for a top-down hand. The expert turns the open
gripper horizontal (approach axis -y, fingers opening along x), reaches the bar (the drawer's
collision geom farthest along +y) from 10 cm in front until the fingertips stop, closes (the
finger bodies end up on the bar, one at its +x end) and pulls 20 cm along +y at half speed; a
grip that slips (the bar 2 cm off where the hand held it) starts over, twice at most. The other
horizontal hand, fingers opening along z across the bar, drives the Panda's second joint to its
limit short of the bar on some init states. Init states 0-19: 20/20, and 20/20 with xyz noise
0.2 (``fixtures/libero/expert_success_goal.md``, ``expert_success_goal_noise0.2.md``). Phases
whose target lies past a surface (the reach, the plate pusher's descent) end when the hand stops
(``_StallWatch``) instead of standing still for the rest of their budget.

``PlatePushExpert`` (``push_the_plate_to_the_front_of_the_stove``): the plate (a floor and a rim
1.9 cm high) goes onto a 8 x 8 cm region of the table ~25 cm away; behind it (-y) is the cabinet,
so there is no room to push it from outside. The expert lowers the closed gripper onto the
plate's centre until the fingertips press on its floor, then moves the hand by what the plate
still has to move (closed loop on the plate's position, half speed): the pressed fingers drag
the plate and meet its rim from the inside. A hand that leaves the plate (7.5 cm off its centre)
starts over from above it, three times at most. The pressing height was found by trial in
a prototype (half a centimetre higher or lower failed on most init states). Init states 0-19: 19/20, 18/20 with xyz noise 0.2.

``DrawerBowlExpert`` (``open_the_top_drawer_and_put_the_bowl_inside``; LIBERO's goal is only
the bowl inside the top drawer's region, a site on the drawer that moves with it): the bowl
stands in front of the cabinet, where the open drawer's tray would hang 16 cm above it with no
room for the arm, so the expert first pushes it 8 cm towards the robot (closed gripper on its
far side), goes back to where it started, opens the top drawer as ``DrawerExpert`` does (shorter
grip holds), backs out of the handle, comes back over the bowl still horizontal (turning down at
once, far out, straightens the elbow and the hand stops short) and turns down, then picks the
bowl by its +y rim and lowers it into the tray (``_IntoDrawer``: the tray as the receptacle, since
the region's own box reaches far above it). It needs 270-290 of the suite's 300 steps, so the
xyz noise's detours make it run out of time on some init states (the records below).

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
from .experts import GAIN, ROT_GAIN, Phase, TaskPlan, WaypointExpert, _rotvec

KNOB_JOINT = "flat_stove_1_button"
LEVER_GEOM = "flat_stove_1_g22"


@dataclass(frozen=True)
class _Phase:
    name: str
    grip: float = 1.0  # -1 open, +1 closed (the fingers push as one block)
    budget: int = 10**9  # steps at most
    tol: float = 0.0  # position tolerance that ends it (0: only its budget or its own test)


class _GoalExpert:
    """What the experts here share: the options they take (independent xyz noise on the executed
    action, nothing else), the simulator handles, and the action rule (position error x GAIN and
    orientation error x ROT_GAIN, clipped; the noise-free action kept as the label)."""

    PHASES: tuple[_Phase, ...] = ()

    def __init__(self, noise: float = 0.0, seed: int = 0, variant: str = "default", rot_noise: float = 0.0,
                 noise_rho: float = 0.0, grip_noise: float = 0.0, labeler: bool = False, **_unused_without_those):
        asked = {"variant": variant != "default", "rot_noise": rot_noise > 0, "noise_rho": noise_rho > 0,
                 "grip_noise": grip_noise > 0, "labeler": labeler}
        if any(asked.values()):
            raise ValueError(f"{type(self).__name__} supports only independent xyz noise, not "
                             + ", ".join(k for k, v in asked.items() if v))
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.grasp_off, self.yaw, self.grasp_clearance = (0.0, 0.0), 0.0, float("nan")
        self.clean_action = np.zeros(7)

    def _bind(self, env):
        """The model, data and grip site of ``env`` (again after every reset: LIBERO rebuilds them)."""
        self.m, self.d = env.sim.model._model, env.sim.data._data
        self.site = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, G.GRIP_SITE)

    @property
    def phase(self) -> _Phase:
        return self.PHASES[self.phase_i]

    def _action(self, err: np.ndarray, R_target: np.ndarray, speed: float = 1.0) -> np.ndarray:
        """The action towards position error ``err`` and orientation ``R_target``, at most
        ``speed`` per axis, with the current phase's grip; the label is kept, the noise added."""
        R = self.d.site_xmat[self.site].reshape(3, 3)
        a = np.zeros(7)
        a[:3] = np.clip(err * GAIN, -speed, speed)
        a[3:6] = np.clip(_rotvec(R_target @ R.T) * ROT_GAIN, -1, 1)
        a[6] = self.phase.grip
        self.clean_action = a.copy()
        if self.noise > 0:
            a[:3] = np.clip(a[:3] + self.rng.normal(0, self.noise, 3), -1, 1)
        return a

    def _noisy(self, clean: np.ndarray) -> np.ndarray:
        """A sub-expert's noise-free action as this expert's label, with this expert's noise."""
        self.clean_action = clean.copy()
        a = clean.copy()
        if self.noise > 0:
            a[:3] = np.clip(a[:3] + self.rng.normal(0, self.noise, 3), -1, 1)
        return a


class _StallWatch:
    """Has the hand stopped? Less than ``still`` metres of motion over the last ``window`` steps,
    after at least ``min_steps`` steps of the phase (a phase whose target lies beyond a surface
    the hand stops at ends there instead of running out its budget while the hand stands still)."""

    def __init__(self, window: int = 5, still: float = 0.001, min_steps: int = 8):
        self.window, self.still, self.min_steps = window, still, min_steps
        self.trail: list[np.ndarray] = []

    def clear(self):
        self.trail = []

    def stopped(self, eef: np.ndarray) -> bool:
        self.trail.append(eef.copy())
        if len(self.trail) < max(self.min_steps, self.window + 1):
            return False
        return bool(np.linalg.norm(self.trail[-1] - self.trail[-1 - self.window]) < self.still)


def _rx(angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` radians about the world x axis."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class StoveKnobExpert(_GoalExpert):
    """Turns LIBERO-Goal's stove knob on by pushing its lever sideways (see the module doc)."""

    PHASES = (_Phase("above"), _Phase("beside"), _Phase("push"), _Phase("retreat"))
    SIDE, PUSH, Z, CLEAR, TOL, STALL, CYCLES = 0.03, 0.06, 0.935, 0.06, 0.01, 20, 4

    def __init__(self, suite: str, task_name: str, **options):
        if suite != "libero_goal" or task_name != "turn_on_the_stove":
            raise ValueError(f"StoveKnobExpert is for libero_goal turn_on_the_stove, not {suite} {task_name}")
        super().__init__(**options)

    def reset(self, env):
        self._bind(env)
        m, d = self.m, self.d
        self.joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, KNOB_JOINT)
        self.lever = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, LEVER_GEOM)
        if self.joint < 0 or self.lever < 0:
            raise ValueError(f"this scene has no {KNOB_JOINT} joint / {LEVER_GEOM} geom")
        self.R0 = d.site_xmat[self.site].reshape(3, 3).copy()
        self.cycle = 0
        self._plan()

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
        return self._action(err, self.R0)


DRAWER_TASKS = {"open_the_middle_drawer_of_the_cabinet": "middle"}
PUSH_TASKS = ("push_the_plate_to_the_front_of_the_stove",)


class DrawerExpert(_GoalExpert):
    """Opens a drawer of LIBERO-Goal's wooden cabinet by pulling its handle bar (module doc)."""

    PHASES = (_Phase("pre", -1.0, 150, 0.008), _Phase("reach", -1.0, 60, 0.008), _Phase("close", 1.0, 15),
              _Phase("pull", 1.0, 120, 0.01), _Phase("release", -1.0, 10), _Phase("back", -1.0))
    FRONT, DEPTH, PULL = 0.10, 0.006, 0.20  # pre-grasp distance, reach past the bar's centre, pull
    PRE_ROT = 0.04  # rad: the turn to horizontal must be this close before reaching
    PULL_SPEED, SLIP, CYCLES = 0.5, 0.02, 3  # pull at half speed; a bar this far from the hand: again
    # the hand turned horizontal: approach axis from down to -y (about world x), rolled a quarter
    # turn about itself so that the fingers open along x
    ROLL = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

    def __init__(self, suite: str, task_name: str, level: str | None = None, **options):
        level = (level or DRAWER_TASKS.get(task_name)) if suite == "libero_goal" else None
        if level not in ("top", "middle", "bottom"):
            raise ValueError(f"DrawerExpert opens a wooden-cabinet drawer of libero_goal, not {suite} {task_name}")
        super().__init__(**options)
        self.level = level

    def reset(self, env):
        self._bind(env)
        m, d = self.m, self.d
        self.joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"wooden_cabinet_1_{self.level}_level")
        if self.joint < 0:
            raise ValueError(f"this scene has no wooden_cabinet_1_{self.level}_level joint")
        self.travel = -float(m.jnt_range[self.joint][0])  # how far it opens (m)
        body = m.jnt_bodyid[self.joint]
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and (m.geom_contype[g] or m.geom_conaffinity[g])]
        self.bar = max(geoms, key=lambda g: d.geom_xpos[g][1])  # the handle: farthest along +y
        self.Rt = _rx(-np.pi / 2) @ d.site_xmat[self.site].reshape(3, 3) @ self.ROLL
        self.phase_i, self.phase_t, self.cycle = 0, 0, 0
        self.watch = _StallWatch()
        self.hold = None
        self.pinched_at = None
        self.bar_from_hand = None

    @property
    def opening(self) -> float:
        """How far the drawer is open (m, 0 closed, ``travel`` all the way)."""
        return -float(self.d.qpos[self.m.jnt_qposadr[self.joint]])

    def _target(self) -> np.ndarray:
        bar = self.d.geom_xpos[self.bar]
        name = self.phase.name
        if name == "pre":
            return bar + [0.0, self.FRONT, 0.0]
        if name in ("reach", "close"):  # closing keeps the hand on the bar, whatever the noise
            return bar - [0.0, self.DEPTH, 0.0]
        if name == "pull":
            return self.pinched_at + [0.0, self.PULL, 0.0]
        if name == "back":
            return self.hold + [0.0, 0.05, 0.05]
        return self.hold  # release: stay where the phase began

    def _slipped(self, eef: np.ndarray) -> bool:
        """During the pull: has the bar moved away from where the pinch held it?"""
        if self.phase.name != "pull":
            return False
        bar = self.d.geom_xpos[self.bar]
        if self.bar_from_hand is None:
            self.bar_from_hand = bar - eef
        return bool(np.linalg.norm(bar - eef - self.bar_from_hand) > self.SLIP)

    def _advance(self, eef: np.ndarray):
        self.watch.clear()
        if self.phase.name == "reach":
            self.pinched_at = eef.copy()
            self.bar_from_hand = None
        if self.phase_i + 1 < len(self.PHASES):
            self.phase_i, self.phase_t = self.phase_i + 1, 0
            self.hold = eef.copy()

    def act(self, env, obs=None) -> np.ndarray:
        eef = self.d.site_xpos[self.site].copy()
        R = self.d.site_xmat[self.site].reshape(3, 3)
        p = self.phase
        self.phase_t += 1
        reached = p.tol > 0 and np.linalg.norm(self._target() - eef) < p.tol
        if p.name == "pre":  # the turn to horizontal must be (nearly) done as well
            reached = reached and np.linalg.norm(_rotvec(self.Rt @ R.T)) < self.PRE_ROT
        if p.name == "reach":  # the fingertips stop at the drawer's face, short of the target
            reached = reached or self.watch.stopped(eef)
        fully_open = self.opening >= self.travel - 0.005
        if p.name == "pull" and fully_open:  # the drawer stops here: the pull is done
            self._advance(eef)
        elif self._slipped(eef) and self.cycle + 1 < self.CYCLES:  # let go, and from the start
            self.cycle += 1
            self.phase_i, self.phase_t = 0, 0
            self.watch.clear()
        elif reached or self.phase_t > p.budget:
            self._advance(eef)
        speed = self.PULL_SPEED if self.phase.name == "pull" else 1.0
        return self._action(self._target() - eef, self.Rt, speed)


class PlatePushExpert(_GoalExpert):
    """Pushes LIBERO-Goal's plate onto a region of the table (module doc)."""

    PHASES = (_Phase("above", budget=60, tol=0.01), _Phase("down", budget=40, tol=0.006),
              _Phase("push", budget=150), _Phase("lift"))  # closed throughout: the fingers push as one
    ABOVE_Z, LIFT_Z = 1.00, 1.05
    PUSH_Z = 0.910  # grip site height while pushing: the closed fingertips press on the plate's floor
    PUSH_SPEED, ESCAPE, DONE, CYCLES = 0.5, 0.075, 0.012, 4  # m: hand this far off the plate: again

    def __init__(self, suite: str, task_name: str, **options):
        if suite != "libero_goal" or task_name not in PUSH_TASKS:
            raise ValueError(f"PlatePushExpert is for libero_goal {', '.join(PUSH_TASKS)}, not {suite} {task_name}")
        super().__init__(**options)

    def reset(self, env):
        self._bind(env)
        m, d = self.m, self.d
        tg = G.TaskGeometry.from_env(env)  # the plate, and the region of the table as its site
        self.plate = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, G.root_body_name(env, tg.object_name))
        self.region = tg.rec_site
        if self.plate < 0 or self.region < 0:
            raise ValueError(f"this scene has no {tg.object_name} body / {tg.receptacle_name} region")
        self.R0 = d.site_xmat[self.site].reshape(3, 3).copy()
        self.phase_i, self.phase_t, self.cycle = 0, 0, 0
        self.watch = _StallWatch()

    def _left(self) -> np.ndarray:
        """How far (xy) the plate still has to go."""
        return self.d.site_xpos[self.region][:2] - self.d.xpos[self.plate][:2]

    def _target(self, eef: np.ndarray) -> np.ndarray:
        plate = self.d.xpos[self.plate][:2]
        name = self.phase.name
        if name == "above":
            return np.array([*plate, self.ABOVE_Z])
        if name == "down":
            return np.array([*plate, self.PUSH_Z])
        if name == "push":  # the hand moves as far as the plate still has to
            return np.array([*(eef[:2] + self._left()), self.PUSH_Z])
        return np.array([eef[0], eef[1], self.LIFT_Z])

    def _next_phase(self, eef: np.ndarray) -> int:
        """The phase to be in now (the current one, the next, or "above" again)."""
        p, i = self.phase, self.phase_i
        if p.name == "push":
            off_plate = np.linalg.norm(eef[:2] - self.d.xpos[self.plate][:2]) > self.ESCAPE
            if off_plate and self.cycle + 1 < self.CYCLES:
                self.cycle += 1
                return 0
            done = np.linalg.norm(self._left()) < self.DONE
            return i + 1 if done or self.phase_t > p.budget else i
        reached = p.tol > 0 and np.linalg.norm(self._target(eef) - eef) < p.tol
        if p.name == "down":  # the fingertips stop on the plate's floor, above the target
            reached = reached or self.watch.stopped(eef)
        return min(i + 1, len(self.PHASES) - 1) if reached or self.phase_t > p.budget else i

    def act(self, env, obs=None) -> np.ndarray:
        eef = self.d.site_xpos[self.site].copy()
        self.phase_t += 1
        nxt = self._next_phase(eef)
        if nxt != self.phase_i:
            self.phase_i, self.phase_t = nxt, 0
            self.watch.clear()
        speed = self.PUSH_SPEED if self.phase.name == "push" else 1.0
        return self._action(self._target(eef) - eef, self.R0, speed)


class _TopDrawer(DrawerExpert):
    """``DrawerExpert`` for the top drawer with shorter grip holds (the bowl's task has 300 steps
    for the push, the drawer and the pick and place)."""

    PHASES = tuple(_Phase(p.name, p.grip, {"close": 10, "release": 6}.get(p.name, p.budget), p.tol)
                   for p in DrawerExpert.PHASES)


class _IntoDrawer(WaypointExpert):
    """The bowl's pick and place with the open drawer's tray as the receptacle: LIBERO's region
    site moves with the drawer, and its box's top is the tray's wall top (the site's own box reaches
    far above the tray, which would carry the bowl too high)."""

    TRAY_FLOOR, TRAY_TOP, HALF = 1.062, 1.121, (0.10, 0.075)
    PHASES = [Phase(p.name, p.grip, p.budget, p.tol, hold=10 if p.name == "close" else p.hold)
              for p in WaypointExpert.PHASES]

    def rec_box(self):
        c = self.d.site_xpos[self.tg.rec_site]
        lo = np.array([c[0] - self.HALF[0], c[1] - self.HALF[1], self.TRAY_FLOOR])
        return lo, np.array([c[0] + self.HALF[0], c[1] + self.HALF[1], self.TRAY_TOP])


class DrawerBowlExpert(_GoalExpert):
    """Opens the top drawer and puts the bowl in it (module doc): the bowl is first pushed 8 cm
    towards the robot (the open drawer would hang over it), then the drawer is opened with
    ``DrawerExpert``, the hand backs out of the handle and turns down again, and a pick and place
    puts the bowl into the tray."""

    PHASES = (_Phase("push_above", 1.0, 40, 0.015), _Phase("push_down", 1.0, 25, 0.01),
              _Phase("push", 1.0, 40), _Phase("push_lift", 1.0, 25, 0.015), _Phase("push_home", 1.0, 40, 0.04),
              _Phase("drawer", -1.0), _Phase("back_out", -1.0, 8), _Phase("withdraw", -1.0, 40, 0.03),
              _Phase("turn_down", -1.0, 50, 0.03),
              _Phase("place", -1.0))
    PUSH_X, PUSH_Z, PUSH_SPEED = 0.095, 0.925, 0.6  # hand centre this far on the bowl's +x side, grip height
    PUSH = 0.08  # how far the bowl is pushed (m, along -x)
    BACK = np.array([0.0, 0.06, 0.0])  # out of the handle
    # then turned down again beside the bowl (this far from its centre in xy, at TURN_Z): towards
    # the robot, not up and away (the arm is near its reach at the handle; going further, the
    # elbow straightens and the hand stops short); the grasp pinches the bowl's +y rim
    TURN_AT, TURN_Z = np.array([-0.045, 0.06]), 1.10
    WITHDRAW_X = 0.0  # still horizontal, the hand first comes back over the bowl (x): nearer the robot
    TURN_EARLY = 0.06  # and starts turning down this far (x) before it gets there

    def __init__(self, suite: str, task_name: str, **options):
        if suite != "libero_goal" or task_name not in DRAWER_BOWL_TASKS:
            raise ValueError(f"DrawerBowlExpert is for libero_goal {', '.join(DRAWER_BOWL_TASKS)}, not {suite} {task_name}")
        super().__init__(**options)
        self.task_name = task_name

    def reset(self, env):
        self._bind(env)
        self.R0 = self.d.site_xmat[self.site].reshape(3, 3).copy()
        self.home = self.d.site_xpos[self.site].copy()
        self.drawer = _TopDrawer("libero_goal", "", level="top")
        self.place = _IntoDrawer("libero_goal", self.task_name, plan=TaskPlan(
            kind="bowl", grasp_depth=0.012, approach_clear=0.05, place_drop=-0.03, carry_clear=0.02,
            grasp=(0.0, 0.045, 0.0)))
        self.place.reset(env)  # the bowl's body and geoms (its grasp is chosen again at "place")
        self.bowl_start = self.d.xpos[self.place.obj_bid].copy()
        self.env = env
        self.phase_i, self.phase_t, self.anchor = 0, 0, self.home

    @property
    def phase(self) -> _Phase:
        p = self.PHASES[self.phase_i]
        inner = {"drawer": lambda: self.drawer.phase.name, "place": lambda: self.place.phase.name}.get(p.name)
        return _Phase(f"{p.name}.{inner()}", p.grip) if inner else p

    def _bowl(self) -> np.ndarray:
        return self.d.xpos[self.place.obj_bid]

    def _target(self, eef: np.ndarray) -> np.ndarray:
        name, bowl = self.PHASES[self.phase_i].name, self._bowl()
        beside = np.array([self.bowl_start[0] + self.PUSH_X, bowl[1], self.PUSH_Z])
        return {"push_above": beside + [0, 0, 1.0 - self.PUSH_Z], "push_down": beside,
                "push": np.array([eef[0] - 0.05, bowl[1], self.PUSH_Z]),
                "push_lift": self.anchor + [0.02, 0, 0.08], "push_home": self.home,
                "back_out": self.anchor + self.BACK,
                "withdraw": np.array([bowl[0] + self.WITHDRAW_X, self.anchor[1] + self.BACK[1], self.TURN_Z]),
                "turn_down": np.array([*(bowl[:2] + self.TURN_AT), self.TURN_Z])}[name]

    def _done(self, eef: np.ndarray) -> bool:
        p = self.PHASES[self.phase_i]
        if p.name == "push":
            return bool(self._bowl()[0] < self.bowl_start[0] - self.PUSH) or self.phase_t > p.budget
        if p.name == "drawer":
            return self.drawer.phase.name == "back"  # released
        if p.name == "back_out":
            return self.phase_t >= p.budget
        if p.name == "turn_down":
            turned = np.linalg.norm(_rotvec(self.R0 @ self.d.site_xmat[self.site].reshape(3, 3).T)) < 0.1
            return (turned and np.linalg.norm(self._target(eef) - eef) < p.tol) or self.phase_t > p.budget
        return np.linalg.norm(self._target(eef) - eef) < p.tol or self.phase_t > p.budget

    def _enter_next(self, eef: np.ndarray):
        self.phase_i, self.phase_t = self.phase_i + 1, 0
        name = self.PHASES[self.phase_i].name
        if name in ("push_lift", "back_out"):
            self.anchor = eef.copy()
        if name == "drawer":
            self.drawer.reset(self.env)
        if name == "place":  # its grasp chosen again for the pushed bowl, about the first orientation
            self.place.reset(self.env)
            self.place.R0, self.place.Rt = self.R0, G.rotz(self.place.yaw) @ self.R0

    def act(self, env, obs=None) -> np.ndarray:
        eef = self.d.site_xpos[self.site].copy()
        self.phase_t += 1
        if self.PHASES[self.phase_i].name != "place" and self._done(eef):
            self._enter_next(eef)
        name = self.PHASES[self.phase_i].name
        if name in ("drawer", "place"):
            inner = self.drawer if name == "drawer" else self.place
            inner.act(env, obs)
            return self._noisy(inner.clean_action)
        R_target = self.R0
        if name == "back_out" or (name == "withdraw" and eef[0] > self._target(eef)[0] + self.TURN_EARLY):
            R_target = self.drawer.Rt
        speed = self.PUSH_SPEED if name == "push" else 1.0
        return self._action(self._target(eef) - eef, R_target, speed)


DRAWER_BOWL_TASKS = ("open_the_top_drawer_and_put_the_bowl_inside",)

#: The LIBERO-Goal tasks with an expert of their own (the others are pick and place).
EXPERTS = {"turn_on_the_stove": StoveKnobExpert, **{t: DrawerExpert for t in DRAWER_TASKS},
           **{t: PlatePushExpert for t in PUSH_TASKS}, **{t: DrawerBowlExpert for t in DRAWER_BOWL_TASKS}}

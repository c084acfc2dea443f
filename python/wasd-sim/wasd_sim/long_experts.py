"""Scripted experts for LIBERO-10 (LIBERO-Long): tasks of two steps, each step one of the
experts the other suites use (privileged state).

``SequenceExpert`` runs its steps one after the other in one episode. A pick-and-place step is a
``WaypointExpert`` given its object and receptacle by name (LIBERO's ``obj_of_interest`` lists
both objects of a two-object task, and the receptacle last). A step ends when its expert has
released and risen ``RETREAT_STEPS`` steps; the next one starts from there with the first step's
hand orientation (a step's expert would otherwise take whatever orientation the hand ended in).

The episode starts with the hand held still until nothing in the scene moves (``settle``, at
most ``SETTLE_STEPS``): in LIVING_ROOM_SCENE2 every init state has the milk carton still falling
after the 10 wait steps (it lands upright beside the cream cheese a few steps later), and a grasp
planned before that is planned around a carton that is not there. The pre-grasp point is higher
than LIBERO-Object's (``HIGH_APPROACH``): at 8 cm the hand's way to it knocked that carton onto
the cream cheese (the cream cheese task failed on all 14 init states tried before these two). Objects go into the basket on either side of its centre
and are lowered into it rather than dropped from its rim (the second can landed on the first, or
a can tipped over); cans are grasped at their centre only; mugs (wider than the open hand) are
pinched by their robot-side wall.

Tasks (``EXPERTS``): the three "put both ... in the basket" tasks, the two mugs onto two plates,
and the mug on the plate with the pudding to the plate's right. Per-task success on init states
0-19 is in ``fixtures/libero/expert_success_long.md`` and, with the collectors' xyz noise,
``expert_success_long_noise0.2.md`` (``python -m wasd_sim.experts --suite libero_10 --tasks
0,1,4,6,7 --episodes 20 [--noise 0.2] --out ...``). Not yet: the stove and moka pots (2, 8), the
bowl in the bottom drawer (3), the book in the caddy (5), the mug in the microwave (9). The
stove's knob is 21 cm farther from the robot than in LIBERO-Goal, and ``StoveKnobExpert``'s push
stalls against the knob there on most init states tried. The moka pot's pick and place onto the
cook region worked on the two init states tried in task 2; in task 8 the hand came down on the
first pot's lid (its box centre is pulled towards the handle) on both tried, and a grasp that
missed sends the carry after an object the hand does not hold (the carry target follows the hand).

Same interface as ``wasd_sim.experts.WaypointExpert`` for episodes and collection (``reset``,
``act``, ``phase.name``, ``clean_action``, the grasp summary fields); only independent xyz noise
on the executed action, as in ``wasd_sim.goal_experts``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np

from . import geometry as G
from .experts import TaskPlan, WaypointExpert
from .goal_experts import _GoalExpert, _Phase


@dataclass(frozen=True)
class PickPlace:
    """One pick-and-place step: ``obj`` into/onto ``rec`` (LIBERO object names), placed
    ``place_offset`` (dx, dy) from the receptacle's centre, with ``plan``'s other knobs."""

    obj: str
    rec: str
    plan: TaskPlan | None = None
    place_offset: tuple = (0.0, 0.0)

    def expert(self, suite: str, task_name: str) -> WaypointExpert:
        plan = self.plan or TaskPlan(kind="object", approach_clear=HIGH_APPROACH)
        if self.rec.startswith("basket"):  # lowered into it, not dropped from its rim (it tips over)
            plan = replace(plan, place_drop=INTO_BASKET)
        plan = replace(plan, place_offset=self.place_offset)
        return WaypointExpert(suite, task_name, plan=plan, names=(self.obj, self.rec))

    def done(self, expert: WaypointExpert) -> bool:
        """Released and risen a few steps."""
        return expert.phase.name == "retreat" and expert.phase_t >= RETREAT_STEPS


RETREAT_STEPS = 8  # steps of a step's retreat before the next step starts

#: Pre-grasp height above the grasp point (m) for LIBERO-10's cluttered scenes: LIBERO-Object's
#: 8 cm lets the hand's way to it sweep through the milk carton standing beside the cream cheese.
HIGH_APPROACH = 0.15


class SequenceExpert(_GoalExpert):
    """The steps of ``STEPS[task_name]`` one after the other (module doc)."""

    SETTLE_STEPS, SETTLED_SPEED = 40, 0.02  # the first step waits until every free body is slower (m/s)

    def __init__(self, suite: str, task_name: str, **options):
        if suite != "libero_10" or task_name not in STEPS:
            raise ValueError(f"SequenceExpert is for libero_10 {', '.join(STEPS)}, not {suite} {task_name}")
        super().__init__(**options)
        self.suite, self.task_name = suite, task_name
        self.steps = STEPS[task_name]
        # what the episode's near-contact geometry follows: the first step's object and receptacle
        # (LIBERO's obj_of_interest may list a plate first)
        self.tracked_names = (self.steps[0].obj, self.steps[0].rec)

    def reset(self, env):
        self._bind(env)
        self.env = env
        self.R0 = self.d.site_xmat[self.site].reshape(3, 3).copy()
        self.home = self.d.site_xpos[self.site].copy()
        self.free_dofs = [int(self.m.jnt_dofadr[j]) for j in range(self.m.njnt)
                          if self.m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        self.settle_t = 0
        self.step_i, self.inner = -1, None

    def _start_next_step(self):
        self.step_i += 1
        self.inner = self.steps[self.step_i].expert(self.suite, self.task_name)
        self.inner.reset(self.env)
        # every step keeps the hand's first orientation (about z, the step's grasp yaw)
        self.inner.R0, self.inner.Rt = self.R0, G.rotz(self.inner.yaw) @ self.R0
        self.grasp_off, self.yaw = tuple(self.inner.grasp_off), float(self.inner.yaw)
        self.grasp_clearance = float(self.inner.grasp_clearance)

    @property
    def phase(self) -> _Phase:
        if self.inner is None:
            return _Phase("settle", -1.0)
        inner = self.inner.phase
        return _Phase(f"{self.step_i}.{inner.name}", inner.grip)

    def _settled(self) -> bool:
        speed = max((float(np.linalg.norm(self.d.qvel[a:a + 3])) for a in self.free_dofs), default=0.0)
        return speed < self.SETTLED_SPEED or self.settle_t >= self.SETTLE_STEPS

    def _step_done(self) -> bool:
        return self.steps[self.step_i].done(self.inner)

    def act(self, env, obs=None) -> np.ndarray:
        if self.inner is None:
            if not self._settled():
                self.settle_t += 1
                return self._action(self.home - self.d.site_xpos[self.site], self.R0)
            self._start_next_step()
        elif self._step_done() and self.step_i + 1 < len(self.steps):
            self._start_next_step()
        self.inner.act(env, obs)
        return self._noisy(self.inner.clean_action)


BASKET_SPREAD = 0.035  # m along y; the basket is ~16 x 17 cm outside, 14 cm high
INTO_BASKET = -0.09  # release with the object's bottom this far below the basket's rim (or at contact)

#: Cans are grasped at their centre only (an off-centre pinch of a cylinder slips).
CAN = TaskPlan(kind="object", approach_clear=HIGH_APPROACH, grasp_offsets=(0.0,))

#: Mugs (9.6 cm across, wider than the open hand) are pinched by the robot-side wall, fingers along x.
MUG = TaskPlan(kind="bowl", approach_clear=HIGH_APPROACH, grasp_depth=0.02, place_drop=0.005,
               grasp=(-0.045, 0.0, np.pi / 2))

#: The LIBERO-10 tasks this module has an expert for, and their steps. Two objects in the basket
#: go to either side of its centre (the second one would otherwise land on the first).
FIRST, SECOND = (0.0, -BASKET_SPREAD), (0.0, BASKET_SPREAD)
#: the pudding's region (10 x 10 cm) touches the plate's rim: its far half keeps it off the rim
AWAY_FROM_PLATE = (0.0, 0.02)
STEPS = {
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket":
        (PickPlace("alphabet_soup_1", "basket_1", CAN, FIRST), PickPlace("tomato_sauce_1", "basket_1", CAN, SECOND)),
    "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket":
        (PickPlace("cream_cheese_1", "basket_1", None, FIRST), PickPlace("butter_1", "basket_1", None, SECOND)),
    "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket":
        (PickPlace("alphabet_soup_1", "basket_1", CAN, FIRST), PickPlace("cream_cheese_1", "basket_1", None, SECOND)),
    "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate":
        (PickPlace("porcelain_mug_1", "plate_1", MUG), PickPlace("white_yellow_mug_1", "plate_2", MUG)),
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate":
        (PickPlace("porcelain_mug_1", "plate_1", MUG), PickPlace("chocolate_pudding_1", "living_room_table_plate_right_region",
                                                      None, AWAY_FROM_PLATE)),
}

EXPERTS = {t: SequenceExpert for t in STEPS}

"""Near-contact geometry from the MuJoCo state (privileged; for verifiers and analysis).

Per step: the minimum surface distance (``mujoco.mj_geomDistance``, metres, negative =
penetration/contact) between the gripper's finger collision geoms and

- the task object's collision geoms (``obj_of_interest[0]``), and
- the receptacle's collision geoms (``obj_of_interest[-1]``, when there are two or more),

plus the distance from the object to the receptacle. ``GeometryTracker`` keeps per-episode minima.
``approach_axis`` / ``tilt_deg``: how far the gripper's approach axis turns away from where it
pointed at the start of an episode (the scripted experts keep it within a few degrees).
Collision geoms of a body = geoms in the subtree of its root body with ``contype`` or
``conaffinity`` non-zero.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

FINGER_GEOMS = (
    "gripper0_finger1_pad_collision",
    "gripper0_finger2_pad_collision",
    "gripper0_finger1_collision",
    "gripper0_finger2_collision",
)
GRIP_SITE = "gripper0_grip_site"
DIST_MAX = 0.5  # metres; mj_geomDistance returns DIST_MAX when farther


def approach_axis(quat_xyzw) -> np.ndarray:
    """The z axis (the approach direction of LIBERO's Panda gripper) of the rotation given by a
    quaternion in robosuite's x, y, z, w order (``robot0_eef_quat``); works on ``[..., 4]``."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def tilt_deg(axis0, quat_xyzw) -> np.ndarray | float:
    """Angle in degrees between ``axis0`` (an ``approach_axis``) and the approach axis of
    ``quat_xyzw``: a turn about the approach axis itself (yaw of a top-down grasp) is not a tilt."""
    c = np.clip(approach_axis(quat_xyzw) @ np.asarray(axis0, dtype=np.float64), -1.0, 1.0)
    return np.degrees(np.arccos(c))


DOWN = np.array([0.0, 0.0, -1.0])  # a top-down gripper's approach axis, world frame


def untilt_rotvec(target, quat_xyzw) -> np.ndarray:
    """The shortest rotation (axis-angle vector, world frame) that turns the approach axis of
    ``quat_xyzw`` onto the unit vector ``target`` (e.g. ``DOWN``); its axis is perpendicular to
    both, so a turn about the approach axis (a top-down gripper's yaw) is left alone. Zero when
    they already agree."""
    z = approach_axis(quat_xyzw)
    a0 = np.asarray(target, dtype=np.float64)
    v = np.cross(z, a0)
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return np.zeros(3)
    return v / s * float(np.arctan2(s, float(z @ a0)))


def rotz(yaw: float) -> np.ndarray:
    """Rotation matrix of ``yaw`` radians about the world vertical."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _qmul(a, b) -> np.ndarray:
    """Hamilton product of quaternions in x, y, z, w order."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def yaw_carried_axis(quat0_xyzw, quat_xyzw) -> np.ndarray:
    """The start pose's approach axis turned about the world vertical by the yaw made since the
    start (the twist about z of ``quat * quat0^-1``): where the scripted expert, which holds
    ``rotz(yaw) @ R0``, keeps the approach axis while it turns."""
    q0 = np.asarray(quat0_xyzw, dtype=np.float64)
    q0 = q0 / np.linalg.norm(q0)
    q = np.asarray(quat_xyzw, dtype=np.float64)
    rel = _qmul(q / np.linalg.norm(q), [-q0[0], -q0[1], -q0[2], q0[3]])
    return rotz(2.0 * np.arctan2(rel[2], rel[3])) @ approach_axis(q0)


def _model_data(env):
    sim = env.sim
    return sim.model._model, sim.data._data


def subtree_bodies(m, root_body_id: int) -> list[int]:
    out = [root_body_id]
    for b in range(m.nbody):
        p = b
        while p != 0 and p != root_body_id:
            p = m.body_parentid[p]
        if p == root_body_id and b != root_body_id:
            out.append(b)
    return out


def collision_geoms_of_body(m, body_name: str) -> list[int]:
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body_name)
    if bid < 0:
        raise KeyError(f"no body {body_name!r}")
    bodies = set(subtree_bodies(m, bid))
    return [
        g
        for g in range(m.ngeom)
        if m.geom_bodyid[g] in bodies and (m.geom_contype[g] != 0 or m.geom_conaffinity[g] != 0)
    ]


def _raw(env):
    """LIBERO's own env under our wrapper (or the raw env itself)."""
    return env.raw if hasattr(env, "raw") else env.env


def is_region(env, name: str) -> bool:
    """Is ``name`` a LIBERO region (a site in ``object_sites_dict``, e.g. ``flat_stove_1_cook_region``)?"""
    return name in getattr(_raw(env), "object_sites_dict", {})


def region_parent(env, name: str) -> str | None:
    """The object or fixture a LIBERO region (a site such as ``flat_stove_1_cook_region`` or
    ``wooden_cabinet_1_top_side``, in ``object_sites_dict``) belongs to; None for a non-region
    or a region of the table."""
    raw = _raw(env)
    site = getattr(raw, "object_sites_dict", {}).get(name)
    if site is None:
        return None
    parent = getattr(site, "parent_name", None)
    return parent if parent in raw.objects_dict or parent in raw.fixtures_dict else None


def root_body_name(env, obj_name: str) -> str:
    """The root body of an object or fixture; for a region, of the object or fixture it is on."""
    raw = _raw(env)
    for d in (raw.objects_dict, raw.fixtures_dict):
        if obj_name in d:
            return d[obj_name].root_body
    parent = region_parent(env, obj_name)
    if parent is not None:
        return root_body_name(env, parent)
    raise KeyError(f"{obj_name!r} is neither an object, a fixture nor a region of one")


def site_box(m, d, site_id: int) -> tuple[np.ndarray, np.ndarray]:
    """World-frame AABB (lo, hi) of a box site (LIBERO regions: half-sizes in ``site_size``)."""
    h = m.site_size[site_id]
    R = d.site_xmat[site_id].reshape(3, 3)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    w = (signs * h) @ R.T + d.site_xpos[site_id]
    return w.min(0), w.max(0)


def finger_geoms(m) -> list[int]:
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FINGER_GEOMS]
    return [i for i in ids if i >= 0]


def min_distance(m, d, geoms_a, geoms_b, distmax: float = DIST_MAX) -> float:
    best = distmax
    fromto = np.zeros(6)
    for a in geoms_a:
        for b in geoms_b:
            dist = mujoco.mj_geomDistance(m, d, a, b, distmax, fromto)
            if dist < best:
                best = dist
    return float(best)


def world_aabb(m, d, geoms) -> tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned bounding box (lo, hi) of the geoms' local AABBs."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for g in geoms:
        c = m.geom_aabb[g, :3]
        h = m.geom_aabb[g, 3:]
        corners = c + signs * h  # 8x3 local
        R = d.geom_xmat[g].reshape(3, 3)
        w = corners @ R.T + d.geom_xpos[g]
        lo = np.minimum(lo, w.min(0))
        hi = np.maximum(hi, w.max(0))
    return lo, hi


@dataclass
class TaskGeometry:
    """Resolved geom ids for one env (re-resolve after each reset: LIBERO hard-resets the model)."""

    object_name: str
    receptacle_name: str | None
    finger: list[int]
    obj: list[int]
    rec: list[int]
    #: the receptacle's site when it is a region (else -1): where to place; ``rec`` then holds
    #: the collision geoms of the object or fixture the region is on (empty for the table's)
    rec_site: int = -1
    #: the root body of the receptacle (of what a region is on); None: none (a table region)
    rec_body: str | None = None

    @classmethod
    def from_env(cls, env, names: tuple[str, str | None] | None = None) -> "TaskGeometry":
        """The task's object and receptacle: ``names`` (object, receptacle or None) when given
        (a multi-step task's current step), else the first and last of LIBERO's
        ``obj_of_interest``."""
        m, _ = _model_data(env)
        if names is None:
            of_interest = list(_raw(env).obj_of_interest)
            names = (of_interest[0], of_interest[-1] if len(of_interest) > 1 else None)
        obj_name, rec_name = names
        region = bool(rec_name) and is_region(env, rec_name)
        rec_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, rec_name) if region else -1
        has_body = bool(rec_name) and (not region or region_parent(env, rec_name) is not None)
        rec_body = root_body_name(env, rec_name) if has_body else None
        rec = collision_geoms_of_body(m, rec_body) if rec_body else []
        return cls(
            object_name=obj_name,
            receptacle_name=rec_name,
            finger=finger_geoms(m),
            obj=collision_geoms_of_body(m, root_body_name(env, obj_name)),
            rec=rec,
            rec_site=rec_site,
            rec_body=rec_body,
        )

    def measure(self, env) -> dict:
        m, d = _model_data(env)
        out = {
            "finger_object": min_distance(m, d, self.finger, self.obj),
            "finger_receptacle": min_distance(m, d, self.finger, self.rec) if self.rec else np.nan,
            "object_receptacle": min_distance(m, d, self.obj, self.rec) if self.rec else np.nan,
        }
        return out


@dataclass
class GeometryTracker:
    """Per-step near-contact geometry with per-episode minima. Call ``reset(env)`` after reset;
    ``names`` (object, receptacle) as in ``TaskGeometry.from_env`` (default: the task's own)."""

    geom: TaskGeometry | None = None
    history: list = field(default_factory=list)

    def reset(self, env, names: tuple[str, str | None] | None = None):
        self.geom = TaskGeometry.from_env(env, names)
        self.history = []

    def step(self, env) -> dict:
        if self.geom is None:
            self.reset(env)
        v = self.geom.measure(env)
        self.history.append(v)
        return v

    def episode_min(self) -> dict:
        if not self.history:
            return {}
        keys = self.history[0].keys()
        return {k: float(np.nanmin([h[k] for h in self.history])) if not all(
            np.isnan(h[k]) for h in self.history) else float("nan") for k in keys}

    def as_arrays(self) -> dict:
        if not self.history:
            return {}
        return {k: np.array([h[k] for h in self.history], dtype=np.float32) for k in self.history[0]}

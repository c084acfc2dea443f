"""Where do the AR target's grasps go wrong? Replays closed-loop episodes of a policy (the same
actions as ``wasd_eval.run``: one fresh env per episode, deterministic per machine) and writes one
JSON line per episode with

* what became of the object (LIBERO-Spatial's bowl, LIBERO-Object's item): its highest lift above
  its start (cm), the first step it is 2 cm up, how often it fell back below 2 cm after being up
  ("drops");
* every grasp attempt (each step where the policy's gripper command turns to close): the
  end effector's offset from the grasp point the scripted expert picks for this layout
  (``WaypointExpert(labeler=True)``, its rim point and yaw), split into the radial (along the
  rim point's direction from the bowl centre; + = outside the rim point) and tangential
  components (other objects: along the expert's grasp yaw and across it) and the height, in cm,
  with the finger aperture and the gripper yaw; then how the attempt went on: how many steps the
  close command lasted before the policy opened again (``close_steps``), and how far the end
  effector moved over its first ``HOLD_STEPS`` close steps (``moved_xy_cm``, ``moved_z_cm``; the
  expert holds still for 15 steps while the fingers take ~9 to close).

Usage (from the repo root, MUJOCO_GL=egl):
  .venv-sim/bin/python results/grasp-failures/trace_grasps.py POLICY.toml RUN.jsonl i/n > out.jsonl
RUN.jsonl names the episodes (task, init_state) to replay, and the outcome each must repeat.
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "fitting-single-task"))
from diagnostics import closed_loop_steps  # noqa: E402

import wasd  # noqa: E402
from wasd_sim import env as E, experts as X  # noqa: E402

HOLD_STEPS = 8


def grasp_attempt(ex, obs, t):
    e, g = ex.eef(), ex.grasp_point()
    lo, hi = ex.obj_box()
    c = (lo + hi) / 2
    d = e[:2] - g[:2]
    if ex.plan.kind == "bowl":  # the rim point's direction from the bowl centre, and along the rim
        off = np.asarray(ex.grasp_off, float)
        u = off / np.linalg.norm(off)
        names = ("radial_cm", "tangential_cm")
    else:  # other objects (LIBERO-Object): along the expert's grasp yaw and across it
        u = np.array([np.cos(ex.yaw), np.sin(ex.yaw)])
        names = ("along_yaw_cm", "across_yaw_cm")
    v = np.array([-u[1], u[0]])
    R = ex.d.site_xmat[ex.site].reshape(3, 3)
    q = obs["robot0_gripper_qpos"]
    return {"t": t, names[0]: round(100 * float(d @ u), 2), names[1]: round(100 * float(d @ v), 2),
            "dz_cm": round(100 * float(e[2] - g[2]), 2), "dx_cm": round(100 * float(d[0]), 2), "dy_cm": round(100 * float(d[1]), 2),
            "centre_dist_cm": round(100 * float(np.linalg.norm(e[:2] - c[:2])), 2),
            "aperture": round(float(q[0] - q[1]), 4), "yaw_deg": round(float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))), 1)}


def lift_key(ex):
    """The object's highest lift's key: bowl_max_lift_cm (LIBERO-Spatial's bowls, as in the
    committed traces), object_max_lift_cm otherwise."""
    return "bowl_max_lift_cm" if ex.plan.kind == "bowl" else "object_max_lift_cm"


def main(cfg, run_jsonl, shard):
    i, n = map(int, shard.split("/"))
    rows = [json.loads(x) for x in open(run_jsonl)]
    pol = wasd.Policy.from_config(cfg)
    for r in rows[i::n]:
        task, init, suite = int(r["task"]), int(r["init_state"]), r.get("suite", "libero_spatial")
        env = E.make_env(suite, task)
        obj = env.obj_of_interest[0]
        ex = z0 = lifted_t = None
        zmax, drops, up, gprev, attempts, done, t = 0.0, 0, False, -1.0, [], False, 0
        for t, obs, a, done in closed_loop_steps(cfg, task, init, int(r["max_steps"]), env=env, pol=pol):
            if ex is None:
                ex = X.WaypointExpert(suite, env.task.name, labeler=True)
                ex.reset(env)
                z0 = float(obs[obj + "_pos"][2])
            dz = float(obs[obj + "_pos"][2]) - z0
            zmax = max(zmax, dz)
            if dz > 0.02 and lifted_t is None:
                lifted_t = t
            drops += int(up and dz <= 0.02)
            up = dz > 0.02
            if a[6] > 0 and gprev <= 0:
                attempts.append(grasp_attempt(ex, obs, t))
                start, cur = ex.eef(), attempts[-1]
                cur["close_steps"] = 0
            if a[6] > 0 and attempts:
                cur["close_steps"] += 1
                if cur["close_steps"] <= HOLD_STEPS + 1:  # the eef as this step's action begins
                    mv = ex.eef() - start
                    cur["moved_xy_cm"] = round(100 * float(np.hypot(mv[0], mv[1])), 2)
                    cur["moved_z_cm"] = round(100 * float(mv[2]), 2)
            gprev = float(a[6])
        print(json.dumps({"task": task, "init_state": init, "success": bool(done), "recorded_success": bool(r["success"]),
                          "steps": t + 1, lift_key(ex): round(100 * zmax, 1), "first_lift_t": lifted_t, "drops": drops,
                          "expert_grasp_offset_cm": [round(100 * float(v), 1) for v in ex.grasp_off],
                          "expert_yaw_deg": round(float(np.degrees(ex.yaw)), 1), "attempts": attempts}), flush=True)


if __name__ == "__main__":
    main(*sys.argv[1:4])

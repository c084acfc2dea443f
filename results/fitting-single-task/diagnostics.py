"""The measurements behind README.md's "What the traces show" (run with .venv-sim/bin/python):

    diagnostics.py grasps DEMO.hdf5            # per demo: grasp offset from the start pose, close/lift steps, eef z at close
    diagnostics.py trace POLICY.toml TASK INIT  # closed loop: action, eef, finger aperture per step (first 120 steps)
    diagnostics.py same A.hdf5 B.hdf5           # are two collections bit-identical (actions, states, frames)?
    diagnostics.py dagger DAGGER.hdf5           # per DAgger rollout: labeler phase runs, the longest "lift" phase
                                                # (object held, label z = +1) and the policy's mean z action in it
"""
import itertools
import sys

import numpy as np


def grasps(path):
    import h5py

    with h5py.File(path, "r") as f:
        d = f["data"]
        for k in sorted(d.keys(), key=lambda k: int(k.split("_")[1])):
            g = d[k]
            ea, ee, fing = g["expert_actions"][()], g["obs/ee_pos"][()], g["obs/gripper_states"][()]
            tc = int(np.argmax(ea[:, 6] > 0))  # first close command
            tl = tc + int(np.argmax(ea[tc:, 2] > 0.9))  # first full-speed lift after it
            print(f"{k:8s} T={len(ea):3d} grasp dxy {np.round(ee[tc, :2] - ee[0, :2], 3)} close@{tc} lift@{tl} "
                  f"eef z at close {ee[tc, 2]:.3f} fingers closed by step {tc + int(np.argmax(fing[tc:, 0] < 0.008))}")


def trace(cfg, task, init):
    import wasd
    from wasd_eval.run import libero_action
    from wasd_sim import env as E

    env = E.make_env("libero_spatial", int(task))
    pol = wasd.Policy.from_config(cfg)
    obs = env.reset_to_init_state(int(init))
    pol.reset()
    obj = env.obj_of_interest[0]
    for t in range(120):
        a, _ = pol.act(env.image(obs), env.instruction, step=t)
        a = libero_action(a)
        print(f"t={t:3d} a_xyz={np.round(a[:3], 2)} g={a[6]:+.0f} eef={np.round(obs['robot0_eef_pos'], 3)} "
              f"fingers={np.round(obs['robot0_gripper_qpos'], 3)} {obj}={np.round(obs[obj + '_pos'], 3)}")
        obs, _, done, _ = env.step(a)
        if done:
            print("success at step", t + 1)
            break


def same(a, b):
    import h5py

    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        da, db = fa["data"], fb["data"]
        ok = sorted(da.keys()) == sorted(db.keys())
        for k in sorted(set(da.keys()) & set(db.keys())):
            for ds in ("actions", "expert_actions", "states", "obs/agentview_rgb"):
                eq = np.array_equal(da[k][ds][()], db[k][ds][()])
                ok &= eq
                print(k, ds, "identical" if eq else "DIFFERENT")
    print("bit-identical" if ok else "different")


def dagger(path):
    import h5py

    with h5py.File(path, "r") as f:
        d = f["data"]
        n_long = 0
        for k in sorted((k for k in d if k.startswith("demo_")), key=lambda k: int(k.split("_")[1])):
            g = d[k]
            ph = np.array([x.decode() for x in g["expert_phase"][()]])
            runs = [(p, len(list(it))) for p, it in itertools.groupby(ph)]
            longest = max([n for p, n in runs if p == "lift"], default=0)
            lift = ph == "lift"
            z = float(g["actions"][lift, 2].mean()) if lift.any() else float("nan")
            n_long += longest >= 40
            print(f"{k:8s} init {int(g.attrs['init_state_idx']):2d} {'success' if g.attrs['success'] else 'fail   '} "
                  f"restarts {int(g.attrs['expert_restarts'])} longest lift {longest:3d} steps, policy mean z in lift {z:+.2f} | "
                  + " ".join(f"{p}:{n}" for p, n in runs))
        print(f"rollouts with a lift phase of >= 40 steps: {n_long}")


if __name__ == "__main__":
    cmd, *rest = sys.argv[1:]
    {"grasps": grasps, "trace": trace, "same": same, "dagger": dagger}[cmd](*rest)

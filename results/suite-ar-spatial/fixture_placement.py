"""Does a LIBERO-Spatial episode start depend on the episode reset before it in the same env?

For tasks 0 and 4, init state 46 is reset (a) after init state 45 in one env reused as before
3fa955b (``fresh_env_per_episode=False``), (b) after 45 with the default rebuild, (c) alone in a
new env; prints the largest fixture body offset (``model.body_pos``) and whether the sim state at
the episode start equals (c)'s. Session 12: task 4 reused 0.0118 m and a different start, rebuilt 0.
Run: .venv-sim/bin/python results/suite-ar-spatial/fixture_placement.py 2>/dev/null | grep '^task' \
     > results/suite-ar-spatial/fixture-placement.txt
"""
import os

import numpy as np
from wasd_sim.env import make_env


def start(env, ep):
    env.reset_to_init_state(ep)
    return env.sim.model._model.body_pos.copy(), env.sim.get_state().flatten()


for task in (0, 4):
    reused = make_env("libero_spatial", task, resolution=64, fresh_env_per_episode=False)
    start(reused, 45)
    pos_r, st_r = start(reused, 46)
    reused.close()
    rebuilt = make_env("libero_spatial", task, resolution=64)
    start(rebuilt, 45)
    pos_f, st_f = start(rebuilt, 46)
    rebuilt.close()
    alone = make_env("libero_spatial", task, resolution=64)
    pos_a, st_a = start(alone, 46)
    alone.close()
    print(f"task {task} init 46 after 45 vs alone: max fixture offset reused {np.abs(pos_r - pos_a).max():.4f} m, "
          f"rebuilt {np.abs(pos_f - pos_a).max():.4f} m; start state equal: reused {np.array_equal(st_r, st_a)}, "
          f"rebuilt {np.array_equal(st_f, st_a)}", flush=True)
os._exit(0)  # skip robosuite's EGL teardown noise

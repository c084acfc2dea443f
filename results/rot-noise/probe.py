"""Scripted-expert episodes with rotation noise (wasd_sim's --rot-noise): per episode the success,
the steps, the approach-axis tilt from the first frame (wasd_sim.geometry.tilt_deg, degrees: the
episode's max and median) and the p90 of the labels' largest |roll|, |pitch| action.

    .venv-sim/bin/python results/rot-noise/probe.py SUITE SIGMA RHO TASKS N_INITS
    e.g. libero_object 0.3 0.9 0,4 3   (xyz noise 0.2 as in the demos; expert seed 1000 * task + init)
"""
import sys

import numpy as np
from wasd_sim import env as E
from wasd_sim import experts as X
from wasd_sim import geometry as G


def main(suite, sigma, rho, tasks, n_inits):
    sigma, rho, n_inits = float(sigma), float(rho), int(n_inits)
    for tid in (int(t) for t in tasks.split(",")):
        env = E.make_env(suite, tid, render=False)
        for i in range(n_inits):
            ex = X.WaypointExpert(suite, env.task.name, noise=0.2, seed=1000 * tid + i,
                                  rot_noise=sigma, rot_noise_rho=rho)
            obs = env.reset_to_init_state(i)  # run_episode resets to the same state again
            axis0 = G.approach_axis(obs["robot0_eef_quat"])
            tilts, labels = [], []

            def on_step(prev, a, r, done, info, obs, _ex=ex, _axis0=axis0, _t=tilts, _l=labels):
                _t.append(float(G.tilt_deg(_axis0, obs["robot0_eef_quat"])))
                _l.append(float(np.abs(_ex.clean_action[3:5]).max()))

            res = X.run_episode(env, i, expert=ex, geometry=False, on_step=on_step)
            print(f"sig {sigma} rho {rho} task {tid} init {i}: success {res['success']} steps {res['steps']} "
                  f"max tilt {max(tilts):.1f} p50 tilt {np.median(tilts):.1f} "
                  f"label |rot| p90 {np.percentile(labels, 90):.2f}", flush=True)
        env.close()


if __name__ == "__main__":
    main(*sys.argv[1:])

"""Place an insertion task's plug by hand in MuJoCo C data (home pose, plug upright over its slots), for
tests that need a seated plug without running the expert."""

import mujoco
import numpy as np


def plug_at_depth(env, depth, lateral=0.0, turned=False) -> mujoco.MjData:
    """MuJoCo C data at the home pose with the plug upright (`turned`: a half turn about the vertical),
    its pin ends `depth` below the slot mouths, shifted `lateral` along the socket's x; forward run, so
    contacts and constraint forces are solved."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(env.ctx.qpos0)
    d.ctrl[:] = np.asarray(env.home_ctrl)
    a = env.ids["object_qadr"]
    d.qpos[a + 3 : a + 7] = [0.0, 0.0, 0.0, 1.0] if turned else [1.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(m, d)
    end = d.site_xpos[list(env.ids["pin_end_sites"])].mean(axis=0)
    slot = d.site_xpos[list(env.ids["slot_sites"])].mean(axis=0)
    d.qpos[a : a + 3] += slot - end + np.array([lateral, 0.0, -depth])
    mujoco.mj_forward(m, d)
    return d

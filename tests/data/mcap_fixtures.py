"""Small episodes for the MCAP and inspect tests: random arrays at tiny resolutions, no simulation."""

from __future__ import annotations

from unitac_jax.data import episode as ep_lib
from unitac_jax.schema import ObsSpec

STEPS = 40
SPEC = ObsSpec(image_hw=(12, 16), tactile_hw=(6, 8))


def make_meta(seed=3, spec=SPEC, **kw):
    return ep_lib.EpisodeMeta(
        task="insert_usb",
        instruction="insert the USB stick into the port",
        seed=seed,
        success=True,
        expert_success=False,
        perturbation_profile="push_default",
        obs_spec=spec,
        scene_mjcf="<mujoco model='scene'><worldbody/></mujoco>",
        extra={"source": "sim"},
        **kw,
    )

"""Per-state cost of the gel sensor and the cameras at a batch of grasping states (jitted, after compile).

    python -m experiments.bench.bench_sensors [--batch 64] [--repeats 5]

The states come from a real MJX squeeze of tests/sim/sensor_scene.py (both pads in contact), so the
contact decoding, ray casting and indentation solve all do real work.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from tests.sim import sensor_scene as sc
from unitac_jax.sim import camera, tactile


def _grasp_states(batch: int):
    m = sc.build_model()
    mx = mjx.put_model(m)
    d0 = mjx.make_data(mx).replace(qpos=jnp.array(sc.initial_qpos(m, "box")))
    travel = sc.CONTACT_TRAVEL["box"]

    def rollout(ctrl):
        d = d0.replace(ctrl=jnp.full((m.nu,), ctrl))
        return jax.lax.scan(lambda d, _: (mjx.step(mx, d), None), d, None, length=200)[0]

    ctrls = travel + jnp.linspace(0.003, 0.02, batch)
    return m, mx, jax.jit(jax.vmap(rollout))(ctrls)


def _time(fn, *args, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-dmtac", action="store_true")
    args = ap.parse_args()
    m, mx, ds = _grasp_states(args.batch)
    ids = sc.ids(m)
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch)
    print(f"device: {jax.devices()[0].device_kind}, batch {args.batch}, best of {args.repeats}")
    presets = ["small"] + ([] if args.skip_dmtac else ["dmtac"])
    for name in presets:
        cfg = tactile.GEL_PRESETS[name]
        fn = jax.jit(jax.vmap(lambda d, k, cfg=cfg: tactile.tactile_fields(cfg, mx, d, ids["pads"], k)))
        c, t = _time(fn, ds, keys, repeats=args.repeats)
        print(
            f"tactile_fields {name:6s} {cfg.height}x{cfg.width}: {t * 1e3:9.2f} ms/batch  "
            f"{t / args.batch * 1e6:9.1f} us/state  (compile {c:.1f} s)"
        )
    fn = jax.jit(jax.vmap(lambda d: tactile.pad_wrenches(mx, d, ids["pads"])))
    c, t = _time(fn, ds, repeats=args.repeats)
    print(f"pad_wrenches:                {t * 1e3:9.2f} ms/batch  {t / args.batch * 1e6:9.1f} us/state")
    cfg = camera.CameraConfig()
    fn = jax.jit(jax.vmap(lambda d: camera.render_cameras(cfg, mx, d, ids["cams"])))
    c, t = _time(fn, ds, repeats=args.repeats)
    print(
        f"render_cameras {cfg.height}x{cfg.width} x{len(ids['cams'])} cams: {t * 1e3:9.2f} ms/batch  "
        f"{t / args.batch * 1e6:9.1f} us/state  (compile {c:.1f} s)"
    )


if __name__ == "__main__":
    main()

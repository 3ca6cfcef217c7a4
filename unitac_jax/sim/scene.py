"""Scene assembly: table, lights, materials, first-person camera, physics options, robot + task.

World frame: z up, the table top is the z = 0 plane, the robot base stands on it at the origin and the
workspace is in front of it (+x). The first-person camera (L515-like) sits above and behind the base.

Collision policy (MJX cost is per candidate pair): every geom has contype = conaffinity = 0 and
the task lists the explicit contact pairs that can matter (pads ↔ held object, object ↔ fixture, object
↔ table). Nothing else collides, so the contact count is fixed by the task, never overflows silently,
and `contact_capacity(mj_model)` is exact.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import mujoco
import numpy as np

from unitac_jax.schema import CONTROL_HZ
from unitac_jax.sim import robot as robot_lib

FIRST_PERSON_CAMERA = "first_person"
TABLE_GEOM = "table"
TABLE_HALF = (0.45, 0.5, 0.02)
TABLE_CENTER = (0.3, 0.0, -0.02)


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    substeps: int = 10  # physics steps per 30 Hz control step: timestep = 1 / (30 · substeps)
    # Newton iterations per physics step (MJX stops earlier once converged). A push on a small, stiffly held
    # part jammed in a fixture (a plug in its socket, a gear on its shaft) needs many of them: an unconverged
    # solve makes the step diverge (docs/EXPERTS.md has the measurement).
    solver_iterations: int = 12
    # Line-search steps per Newton iteration. Stiff friction rows (elliptic cone, impratio in the hundreds)
    # need more than 6: MuJoCo C's unconverged line search then shoots a pencil or tube squeezed between
    # the pads out of the grasp at a grip change; 20 converge.
    ls_iterations: int = 6
    integrator: str = "implicitfast"
    # Friction cone and frictional-to-normal impedance ratio. MuJoCo's friction is soft: under a tangential
    # load L inside the cone a held part creeps at v ≈ R_f·L / b, with R_f the friction rows' regulariser
    # (the normal row's divided by `impratio`) and b the reference damping, which the 2-timestep rule caps.
    # So `impratio` is the lever that brings the creep down to Coulomb's "no slip below the limit"; in
    # MuJoCo C it works with the elliptic cone (MuJoCo's advice for a large impratio), not the pyramidal
    # one. MJX in float32 does not resolve such stiff friction rows (a held part jitters and the solve
    # goes non-finite under load), so the scene keeps the pyramidal cone at impratio 1 until it does.
    # docs/SIM.md "Friction" has the lever table (experiments/probes/friction_law.py).
    cone: Literal["pyramidal", "elliptic"] = "pyramidal"
    impratio: float = 1.0
    # Static friction for the held part: a stick–slip element (unitac_jax/sim/stiction.py) welds the part to
    # the hand while the grasp's load is inside the pads' Coulomb limit, because soft friction alone creeps
    # (a held part slid through the pads under any load, whatever the grip). On by default; False gives the
    # creeping grasp every dataset and success figure made before it was turned on (docs/SIM.md "Friction").
    stiction: bool = True
    stick_speed: float = 0.01  # m/s: the part re-sticks below this speed relative to the hand
    stick_spin: float = 0.5  # rad/s: ... and below this spin
    # ... or, at any speed, once the load is back under this fraction of the Coulomb limit: kinetic friction
    # (μ_k ≈ 0.9 μ_s) then stops a slide within a substep (t = m·v / (μ_k·F − L): microseconds for these parts),
    # which the soft friction rows of the slip state cannot do (they let the part creep at a load-proportional
    # speed, so a slide started by a spike kept going under any load). 0: the speed test alone.
    stick_load_fraction: float = 0.9
    stick_min_normal: float = 0.05  # N per pad: both pads must press at least this hard to hold the part
    # The weld's impedance: d near 1, because a soft weld's offset under a load grows as (1 − d) / d.
    stick_solref: tuple[float, float] = (0.0067, 1.0)  # the stiffest the 2-timestep rule allows at 10 substeps
    stick_solimp: tuple[float, float, float] = (0.9998, 0.9998, 0.001)

    @property
    def timestep(self) -> float:
        return 1.0 / (CONTROL_HZ * self.substeps)


_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
_INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}


def new_spec(physics: PhysicsConfig, name: str) -> mujoco.MjSpec:
    if physics.substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {physics.substeps}")
    if physics.integrator not in _INTEGRATORS:
        raise ValueError(f"integrator {physics.integrator!r} unknown; use one of {sorted(_INTEGRATORS)}")
    if physics.cone not in _CONES:
        raise ValueError(f"cone {physics.cone!r} unknown; use one of {sorted(_CONES)}")
    if physics.impratio <= 0:
        raise ValueError(f"impratio must be positive, got {physics.impratio}")
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.option.timestep = physics.timestep
    spec.option.iterations = physics.solver_iterations
    spec.option.ls_iterations = physics.ls_iterations
    spec.option.integrator = _INTEGRATORS[physics.integrator]
    spec.option.impratio = physics.impratio
    spec.option.cone = _CONES[physics.cone]
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    # Euler damping is implicit in implicitfast already; eulerdamp would add a solve MJX does not need.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # joint ranges in radians, as in the RM75 table
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    return spec


def add_environment(spec: mujoco.MjSpec) -> None:
    """Table, light, first-person camera, and the shared materials."""
    spec.add_material(name="table_mat", rgba=[0.55, 0.42, 0.3, 1.0])
    spec.worldbody.add_light(name="key_light", pos=[0.2, -0.3, 1.5], dir=[0.1, 0.2, -1.0], diffuse=[0.8, 0.8, 0.8])
    spec.worldbody.add_geom(
        name=TABLE_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(TABLE_HALF),
        pos=list(TABLE_CENTER),
        material="table_mat",
        contype=0,
        conaffinity=0,
        friction=[0.6, 0.005, 0.0001],
    )
    # Behind the base and off to its right, so the arm (which works in the x-z plane at home) does not
    # fill the view, as a head-mounted L515 sees past the arm's shoulder.
    cam_pos = np.array([-0.2, -0.4, 0.75])
    target = np.array([0.35, 0.0, 0.03])
    spec.worldbody.add_camera(
        name=FIRST_PERSON_CAMERA, pos=list(cam_pos), quat=list(robot_lib.lookat_quat(cam_pos, target)), fovy=55.0
    )


# Contact softness: MuJoCo's default time constant (20 ms) lets the light task objects (10–50 g) sink
# ~2 mm into the pads under a 4 N grip; 7 ms (≥ 2 physics steps, MuJoCo's stability rule) keeps the
# solver's penetration at ~0.2 mm, below the clearances that matter.
PAIR_SOLREF = (0.007, 1.0)
PAIR_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)


# Pad–object pairs get condim 6: torsional friction about the contact normal (without it a small part
# held by two flat pads spins in the grasp under a light torque, since only the corner contacts' tangential
# friction resists) and a little rolling friction. MJX supports condim 3/4/6 with either cone (elliptic:
# condim rows per contact, pyramidal: 2·(condim − 1); `tactile.contact_forces` decodes both). Torsional coefficient
# (m): for a uniformly pressed disc patch of radius a the torsional limit is (2/3)·μ·a·fn; μ 1.2 and
# a ≈ 5 mm give ≈ 4 mm. Rolling friction resists the part tipping about a pad tangent (a gel pad
# wraps a little around the part): 0.5 mm, small against the 4-point patch's own lever.
PAD_CONDIM = 6
PAD_TORSIONAL = 0.004
PAD_ROLLING = 0.0005


def add_pair(
    spec: mujoco.MjSpec, geom1: str, geom2: str, friction=None, condim: int | None = None, solimp=None
) -> None:
    """An explicit contact pair with the scene's solref / solimp (`solimp` None: PAIR_SOLIMP). `condim`
    None: 6 for a pair with a gel pad (torsional + rolling friction, see PAD_CONDIM), 3 otherwise."""
    pad_pair = geom1 in robot_lib.PAD_GEOMS or geom2 in robot_lib.PAD_GEOMS
    if condim is None:
        condim = PAD_CONDIM if pad_pair else 3
    pair = spec.add_pair(geomname1=geom1, geomname2=geom2, condim=condim)
    pair.solref = list(PAIR_SOLREF)
    pair.solimp = list(PAIR_SOLIMP if solimp is None else solimp)
    if friction is not None:
        # Pair friction has five entries (two tangential, torsional, two rolling).
        mu = float(friction)
        if pad_pair:
            pair.friction = [mu, mu, PAD_TORSIONAL, PAD_ROLLING, PAD_ROLLING]
        else:
            pair.friction = [mu, mu, 0.005, 0.0001, 0.0001]


def contact_capacity(m: mujoco.MjModel) -> int:
    """Contact slots MJX allocates for this model: sum over explicit pairs of the pair collider's ncon."""
    from mujoco.mjx._src import collision_driver

    total = 0
    for i in range(m.npair):
        g1, g2 = m.pair_geom1[i], m.pair_geom2[i]
        t1, t2 = sorted((int(m.geom_type[g1]), int(m.geom_type[g2])))
        fn = collision_driver._COLLISION_FUNC[(mujoco.mjtGeom(t1), mujoco.mjtGeom(t2))]
        total += fn.ncon
    return total

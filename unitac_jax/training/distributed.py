"""Multi-host start-up (`jax.distributed`) and which part of the data each process owns.

One process per host (node) drives all of that host's GPUs; `maybe_initialize_distributed()` joins the
processes into one JAX runtime before anything touches a device, so `jax.devices()` then lists every GPU
of every host and `training.mesh.make_mesh` spans them all. On a single process it does nothing.

Where the coordinator comes from, first match wins:
1. explicit arguments (the CLI's `--distributed.*` flags, see `add_cli_flags` / `from_cli_args`);
2. `UNITAC_COORDINATOR=host:port` with `UNITAC_NUM_PROCESSES` and `UNITAC_PROCESS_ID`;
3. a SLURM job step of more than one task (`SLURM_NTASKS` > 1): JAX's own SLURM detection reads the
   node list and task ids, so `jax.distributed.initialize()` is called without arguments.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Mapping

import numpy as np

ENV_COORDINATOR = "UNITAC_COORDINATOR"
ENV_NUM_PROCESSES = "UNITAC_NUM_PROCESSES"
ENV_PROCESS_ID = "UNITAC_PROCESS_ID"
ENV_LOCAL_DEVICES = "UNITAC_LOCAL_DEVICE_IDS"

_initialized: "DistributedSpec | None" = None


@dataclasses.dataclass(frozen=True)
class DistributedSpec:
    """How this process joins the job. `coordinator=None` with `source='slurm'` lets JAX read SLURM."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    local_device_ids: tuple[int, ...] | None = None
    source: str = "args"  # "args" | "env" | "slurm"

    def initialize_kwargs(self) -> dict:
        kw = {}
        if self.coordinator is not None:
            kw.update(
                coordinator_address=self.coordinator, num_processes=self.num_processes, process_id=self.process_id
            )
        if self.local_device_ids is not None:
            kw["local_device_ids"] = list(self.local_device_ids)
        return kw


def _int(value: str, name: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not an integer") from None


def _device_ids(text: str | None) -> tuple[int, ...] | None:
    if not text:
        return None
    return tuple(_int(t, ENV_LOCAL_DEVICES) for t in text.split(",") if t.strip())


def _validated(coordinator, num_processes, process_id, source, local=None) -> DistributedSpec:
    if ":" not in coordinator:
        raise ValueError(f"coordinator {coordinator!r} must be host:port (e.g. node001:12345)")
    if num_processes is None or process_id is None:
        raise ValueError(
            f"coordinator {coordinator!r} given without the process count and this process's id: "
            f"set {ENV_NUM_PROCESSES} and {ENV_PROCESS_ID} (or --distributed.num_processes / "
            "--distributed.process_id)"
        )
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"process_id {process_id} must be in 0..{num_processes - 1} (num_processes {num_processes})")
    return DistributedSpec(coordinator, num_processes, process_id, local, source)


def resolve_spec(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> DistributedSpec | None:
    """The spec this process should initialise with, or None for a single-process run (pure: reads `environ`)."""
    env = os.environ if environ is None else environ
    local = _device_ids(env.get(ENV_LOCAL_DEVICES))
    if coordinator is not None:
        return _validated(coordinator, num_processes, process_id, "args", local)
    if env.get(ENV_COORDINATOR):
        n = env.get(ENV_NUM_PROCESSES)
        i = env.get(ENV_PROCESS_ID)
        return _validated(
            env[ENV_COORDINATOR],
            None if n is None else _int(n, ENV_NUM_PROCESSES),
            None if i is None else _int(i, ENV_PROCESS_ID),
            "env",
            local,
        )
    ntasks = env.get("SLURM_NTASKS") or env.get("SLURM_NPROCS")
    if ntasks is not None and _int(ntasks, "SLURM_NTASKS") > 1:
        if "SLURM_STEP_NODELIST" not in env and "SLURM_JOB_NODELIST" not in env:
            raise ValueError(
                "SLURM_NTASKS > 1 but no SLURM_STEP_NODELIST/SLURM_JOB_NODELIST: launch with srun "
                f"inside an allocation, or set {ENV_COORDINATOR}"
            )
        return DistributedSpec(None, None, None, local, "slurm")
    if num_processes not in (None, 1) or process_id not in (None, 0):
        raise ValueError("num_processes/process_id given without a coordinator address (host:port)")
    return None


def maybe_initialize_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> DistributedSpec | None:
    """Call `jax.distributed.initialize` once when this is one process of several; no-op otherwise.

    Must run before any other JAX call that touches devices. A second call with the same spec is a no-op;
    with a different one it raises (the runtime cannot be re-joined with other settings).
    """
    global _initialized
    spec = resolve_spec(coordinator, num_processes, process_id, environ)
    if _initialized is not None:
        if spec is not None and spec != _initialized:
            raise RuntimeError(
                f"jax.distributed already initialised with {_initialized}; cannot re-initialise with {spec}"
            )
        return _initialized
    if spec is None:
        return None
    import jax

    jax.distributed.initialize(**spec.initialize_kwargs())
    _initialized = spec
    return spec


# ---- CLI flags -------------------------------------------------------------------------------------------------
def add_cli_flags(parser) -> None:
    g = parser.add_argument_group("multi-host (jax.distributed); default: UNITAC_* or SLURM environment")
    g.add_argument(
        "--distributed.coordinator",
        dest="dist_coordinator",
        default=None,
        metavar="HOST:PORT",
        help="address of process 0's coordinator service",
    )
    g.add_argument("--distributed.num_processes", dest="dist_num_processes", type=int, default=None)
    g.add_argument("--distributed.process_id", dest="dist_process_id", type=int, default=None)


def from_cli_args(args) -> DistributedSpec | None:
    return maybe_initialize_distributed(
        getattr(args, "dist_coordinator", None),
        getattr(args, "dist_num_processes", None),
        getattr(args, "dist_process_id", None),
    )


# ---- host-local data ---------------------------------------------------------------------------------------------
def process_episode_range(num_episodes: int, process_index: int, process_count: int) -> range:
    """The contiguous block of global episode indices process `process_index` synthesises or loads.

    Blocks are equal so every process holds the same number of rows of a globally sharded batch; the
    global count must therefore divide evenly (pad the request up rather than silently dropping episodes).
    Episode i is always seeded `fold_in(key, i)`, so the union over processes equals one process's run.
    """
    if process_count < 1 or not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} must be in 0..{process_count - 1}")
    if num_episodes % process_count:
        raise ValueError(
            f"{num_episodes} episodes do not split evenly over {process_count} processes; "
            f"use a multiple of {process_count}"
        )
    per = num_episodes // process_count
    return range(process_index * per, (process_index + 1) * per)


def local_episode_range(num_episodes: int) -> range:
    """`process_episode_range` for this process of the running JAX job."""
    import jax

    return process_episode_range(num_episodes, jax.process_index(), jax.process_count())


def local_profile_index(profile_index, num_episodes: int) -> np.ndarray:
    """This process's slice of a global per-episode profile assignment."""
    r = local_episode_range(num_episodes)
    return np.asarray(profile_index)[r.start : r.stop]


def is_main_process() -> bool:
    """Only process 0 of a multi-host run writes the run directory (a shared file system is assumed); the
    others compute the same things and keep them in memory. Orbax coordinates checkpoint writes itself."""
    import jax

    return jax.process_index() == 0

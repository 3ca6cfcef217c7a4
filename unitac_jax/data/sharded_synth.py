"""The synthesis program with its episode batch split over every device (of every host).

`make_sharded_program(env, expert, num_episodes, ...)` wraps `synth.make_program` in `jax.shard_map` over
a 1-D device mesh: device d runs the per-device program on episodes
`first_index + d * n_local ... + n_local - 1`, so each episode is still seeded `fold_in(key, index)` and
the result equals the unsharded program's episode by episode. Episodes are independent, so no device
talks to another during the rollout: scaling is limited only by the slowest device. The output
`SynthOutput` is a global array sharded on its leading (episode) axis; `host_local(out)` gives this
process's episodes as numpy, `synth.to_host(out)` the whole batch on a single host.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from unitac_jax.data import synth as synth_lib
from unitac_jax.data.exploration import ExplorationNoise
from unitac_jax.data.labels import LabelConfig

EPISODE_AXIS = "episodes"


def episode_mesh(devices: list | None = None) -> Mesh:
    """A 1-D mesh over `devices` (default: all devices of all processes)."""
    devices = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devices), (EPISODE_AXIS,))


@dataclasses.dataclass(frozen=True)
class ShardedSynthProgram:
    """`program(key, first_index=0, profile_index=None) -> SynthOutput`, episodes sharded over `mesh`."""

    local: synth_lib.SynthProgram  # the per-device program (num_episodes // devices episodes)
    mesh: Mesh
    num_episodes: int
    _fn: Any

    @property
    def steps(self) -> int:
        return self.local.steps

    @property
    def profiles(self) -> tuple[str, ...]:
        return self.local.profiles

    @property
    def exploration(self) -> ExplorationNoise:
        return self.local.exploration

    @property
    def sharding(self) -> NamedSharding:
        return NamedSharding(self.mesh, P(EPISODE_AXIS))

    def _global(self, value, sharding):
        # make_array_from_callback also builds inputs of a mesh that spans other hosts' devices.
        value = np.asarray(value)
        return jax.make_array_from_callback(value.shape, sharding, lambda idx: value[idx])

    def _inputs(self, key, first_index, profile_index):
        if profile_index is None:
            profile_index = np.zeros((self.num_episodes,), np.int32)
        profile_index = np.asarray(profile_index, np.int32)
        n_prof = len(self.profiles)
        if profile_index.shape != (self.num_episodes,) or not ((0 <= profile_index) & (profile_index < n_prof)).all():
            raise ValueError(
                f"profile_index must be [{self.num_episodes}] ints in 0..{n_prof - 1} "
                f"(profiles {self.profiles}), got {profile_index!r}"
            )
        if jax.dtypes.issubdtype(getattr(key, "dtype", np.uint32), jax.dtypes.prng_key):
            raise TypeError(
                "pass a raw uint32 key (jax.random.PRNGKey(seed)), not a typed jax.random.key: "
                "the key is placed on every device as plain data"
            )
        rep = NamedSharding(self.mesh, P())
        return (
            self._global(jax.device_get(key), rep),
            self._global(np.int32(first_index), rep),
            self._global(profile_index, self.sharding),
        )

    def __call__(self, key: jax.Array, first_index: int = 0, profile_index=None) -> synth_lib.SynthOutput:
        return self._fn(*self._inputs(key, first_index, profile_index))

    def lower(self, key: jax.Array):
        return self._fn.lower(*self._inputs(key, 0, None))


def make_sharded_program(
    env,
    expert,
    num_episodes: int,
    steps: int | None = None,
    profile: str | tuple[str, ...] | None = None,
    *,
    mesh: Mesh | None = None,
    randomize: bool = True,
    record: bool = True,
    label_config: LabelConfig = LabelConfig(),
    exploration: ExplorationNoise = ExplorationNoise(),
    executor=None,
) -> ShardedSynthProgram:
    """`synth.make_program` with the `num_episodes` batch split evenly over the devices of `mesh`
    (default `episode_mesh()`: all devices). A multi-axis mesh is flattened to one episode axis."""
    if mesh is None:
        mesh = episode_mesh()
    elif mesh.axis_names != (EPISODE_AXIS,):
        mesh = episode_mesh(list(mesh.devices.flat))
    n_dev = mesh.devices.size
    if num_episodes < 1 or num_episodes % n_dev:
        raise ValueError(
            f"num_episodes={num_episodes} must be a positive multiple of the {n_dev} devices of the "
            f"mesh (each device runs the same number of episodes); use "
            f"{max(n_dev, -(-num_episodes // n_dev) * n_dev)}"
        )
    n_local = num_episodes // n_dev
    local = synth_lib.make_program(
        env,
        expert,
        n_local,
        steps,
        profile,
        randomize=randomize,
        record=record,
        label_config=label_config,
        exploration=exploration,
        executor=executor,
    )

    def per_device(key, first_index, profile_index):
        offset = jax.lax.axis_index(EPISODE_AXIS).astype(jnp.int32) * n_local
        return local._fn(key, first_index + offset, profile_index)

    # check_vma off: the MJX rollout mixes replicated (model) and per-device values in ways the
    # varying-axis checker cannot type, and nothing here communicates across devices anyway.
    fn = jax.jit(
        jax.shard_map(
            per_device, mesh=mesh, in_specs=(P(), P(), P(EPISODE_AXIS)), out_specs=P(EPISODE_AXIS), check_vma=False
        )
    )
    return ShardedSynthProgram(local=local, mesh=mesh, num_episodes=num_episodes, _fn=fn)


def host_local(out: Any) -> Any:
    """This process's rows of a globally sharded output, as numpy (the whole batch on a single host).

    Rows come back in global episode order; replicated copies of a shard are taken once.
    """

    def local(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return np.asarray(x)
        shards = {}
        for s in x.addressable_shards:
            start = (s.index[0].start or 0) if s.index else 0
            shards.setdefault(start, s.data)
        return np.concatenate([np.asarray(shards[k]) for k in sorted(shards)], axis=0)

    return jax.tree_util.tree_map(local, out)

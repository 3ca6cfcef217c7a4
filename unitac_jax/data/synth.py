"""The one compiled synthesis program: reset → expert rollout → perturbation → labels, for a batch.

`make_program(env, expert, num_episodes, steps, profile)` builds a `SynthProgram`; calling it with a key
runs ONE jitted function (vmap over episodes, `lax.scan` over control steps, no host round trip per
step) and returns device arrays: an `EpisodeBatch` whose `time_ns` still holds int32 step indices
(int64 does not live on device in JAX's default 32-bit mode) plus per-episode outcomes. `to_host` moves
a result to numpy and fills `time_ns` with `episode.control_times_ns`. `synthesize(...)` does both.

Row t of an episode describes the state after t control steps and what the expert did from it:
obs (images, tactile, proprio), labels and pad wrenches of that state; `perturbation[t]` the external
wrench that acted during the control interval that ended in it and `perturbed[t]` whether one did;
`recovery[t]` the expert's recovery flag at that state (see `experts.common.track_recovery`);
`action[t]` the expert's joint targets from it. Success is the task predicate after the last action.

Episode i of a call with key k uses `jax.random.fold_in(k, first_index + i)`: an episode depends only on
the key and its index, not on the batch size, so a dataset written in batches is reproducible episode by
episode. With `randomize=True` each episode also gets its own domain-randomised model (pair friction,
object mass: `env.randomized_models`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax.data import episode as episode_lib
from unitac_jax.data import exploration as exploration_lib
from unitac_jax.data.exploration import ExplorationNoise
from unitac_jax.data.labels import LabelConfig, make_labeler
from unitac_jax.sim import perturb as perturb_lib


@dataclasses.dataclass(frozen=True)
class SynthOutput:
    batch: episode_lib.EpisodeBatch
    success: Any  # [N] bool: task predicate after the last step
    ever_success: Any  # [N] bool: the predicate held at some step
    episode_index: Any  # [N] int32: index folded into the key
    # Per-step diagnostics outside the episode layout: "phase" [N, T] (the expert's phase index) and
    # "task_force" [N, T] (the task's own privileged contact force, N: plug tip / sponge on the world) and
    # "sim_error" [N, T] (the env rejected that step's physics as diverged and kept the previous state).
    trace: Any = None


jax.tree_util.register_dataclass(
    SynthOutput, data_fields=["batch", "success", "ever_success", "episode_index", "trace"], meta_fields=[]
)


NOISE_KEY = 0xDA27  # folded into an episode's key for its exploration noise


def _episode_key(key, index):
    return jax.random.fold_in(key, index)


def reset_episode(env, profiles, key, model, profile_index, fixture_shift=None):
    """env.reset, with the push schedule drawn from `profiles[profile_index]` (PerturbProfile objects) from
    the sub-key the env itself would use (so the same seed gives the same scene under every profile);
    `fixture_shift` as `env.reset` takes it."""
    state = env.reset(key, model, fixture_shift)
    if profiles:
        _, k_perturb, _ = jax.random.split(key, 3)
        options = [perturb_lib.sample(p, k_perturb) for p in profiles]
        chosen = jax.tree.map(lambda *xs: jnp.stack(xs)[profile_index], *options)
        state = state.replace(perturb=chosen)
    return state


def profile_assignment(episode_index, episodes: int, perturbed: int | None) -> np.ndarray:
    """Profile index per episode of a dataset of `episodes`: 0 for all with one profile (`perturbed` None);
    with `perturbed` of them under the second profile, episode i gets 1 when floor((i+1)·r/n) > floor(i·r/n),
    computed in integers, so every prefix holds the share r/n exactly and the whole dataset exactly r."""
    i = np.asarray(episode_index, np.int64)
    if perturbed is None:
        return np.zeros(i.shape, np.int32)
    if not 0 <= perturbed <= episodes:
        raise ValueError(f"perturbed: {perturbed} of {episodes} episodes")
    return (((i + 1) * perturbed) // episodes > (i * perturbed) // episodes).astype(np.int32)


def expert_row(expert, labeler, record: bool, state, es, lcarry, model=None):
    """The expert's action from one env state and the episode row that records it (obs, labels, pad wrenches,
    push, recovery flag; images and tactile only with `record`): (expert state, labeler carry, row, action).
    The caller steps the env."""
    lcarry, labels = labeler(lcarry, state, model)
    es, action = expert.act(es, state, model)
    row = episode_lib.Episode(
        images=state.obs["images"] if record else None,
        tactile=state.obs["tactile"] if record else None,
        proprio=state.obs["proprio"],
        action=action,
        labels=labels,
        pad_wrench=state.info["pad_wrench"].astype(jnp.float32),
        perturbation=state.perturb.wrench.astype(jnp.float32),
        perturbed=perturb_lib.pushed(state.perturb),
        recovery=es.recovering,
        time_ns=state.step,
    )
    return es, lcarry, row, action


def _episode_step(env, expert, labeler, record: bool, exploration: ExplorationNoise, executor, carry, model):
    """One control step of one episode: labels, the expert's action, the env step; its row and trace.
    With an executor the env executes the executor's action, with exploration noise that (or the
    expert's) action perturbed; the row always keeps the expert's."""
    state, es, lcarry, noise_state, xs = carry
    task_force = env.privileged(state, model).get("contact_force", jnp.zeros(()))
    es, lcarry, row, action = expert_row(expert, labeler, record, state, es, lcarry, model)
    executed = action
    if executor is not None:
        xs, executed = executor.act(xs, state, model)
    if exploration.enabled:
        noise_state, offset = exploration_lib.advance(exploration, noise_state, state.step)
        executed = executed + offset
    state = env.step(state, executed, model)
    trace = {"phase": es.phase, "task_force": task_force.astype(jnp.float32), "sim_error": state.sim_error}
    if exploration.enabled:
        trace["exploration"] = (executed - action)[: exploration_lib.NUM_ARM_JOINTS]
    if executor is not None:
        trace["executor_phase"] = xs.phase
        trace["executed_differs"] = jnp.any(executed != action)
    return (state, es, lcarry, noise_state, xs), (row, trace)


def rollout(
    env,
    expert,
    labeler,
    profiles,
    steps: int,
    keys,
    models=None,
    model_axes=None,
    record: bool = True,
    profile_index=None,
    exploration: ExplorationNoise = ExplorationNoise(),
    executor=None,
):
    """A batch of episodes (pure): `keys` [N], `models` batched along `model_axes` (None: the env's model).
    The exploration noise of episode i is seeded by `fold_in(keys[i], NOISE_KEY)`, so the scene and the
    push schedule do not depend on whether there is noise. `executor`: an expert whose actions are
    executed while `expert`'s are recorded (see `make_program`).

    Returns (Episode rows [N, T] with int32 time, trace dict [N, T], final env states [N]).
    lax.scan over time of a vmapped step rather than vmap of a per-episode scan: the same program, but the
    step is traced once, where vmap of a scan traces it unbatched and then batches its jaxpr again (about
    a third of the trace time of the synthesis program on CPU).
    """
    n = keys.shape[0]
    profile_index = jnp.zeros((n,), jnp.int32) if profile_index is None else profile_index
    state = jax.vmap(lambda k, m, p: reset_episode(env, profiles, k, m, p), in_axes=(0, model_axes, 0))(
        keys, models, profile_index
    )
    es = jax.vmap(expert.init)(state)
    lcarry = jax.vmap(labeler.init)(state)
    noise_state = jax.vmap(lambda k: exploration_lib.init(exploration, jax.random.fold_in(k, NOISE_KEY)))(keys)
    xs = None if executor is None else jax.vmap(executor.init)(state)
    step = jax.vmap(
        functools.partial(_episode_step, env, expert, labeler, record, exploration, executor), in_axes=(0, model_axes)
    )

    def body(carry, _):
        return step(carry, models)

    (state, *_), (rows, trace) = jax.lax.scan(body, (state, es, lcarry, noise_state, xs), None, length=steps)
    time_major_to_batch = lambda x: jnp.swapaxes(x, 0, 1)
    return jax.tree.map(time_major_to_batch, rows), jax.tree.map(time_major_to_batch, trace), state


@dataclasses.dataclass(frozen=True)
class SynthProgram:
    """A compiled batch synthesiser; `program(key, first_index=0) -> SynthOutput` (device arrays)."""

    env: Any
    expert: Any
    num_episodes: int
    steps: int
    profiles: tuple[str, ...]
    randomize: bool
    record: bool
    _fn: Any
    exploration: ExplorationNoise = ExplorationNoise()
    executor: Any = None

    def __call__(self, key: jax.Array, first_index: int = 0, profile_index=None) -> SynthOutput:
        """`profile_index` [N] picks each episode's profile from `profiles` (default: the first)."""
        if profile_index is None:
            profile_index = np.zeros((self.num_episodes,), np.int32)
        profile_index = np.asarray(profile_index, np.int32)
        if (
            profile_index.shape != (self.num_episodes,)
            or not ((0 <= profile_index) & (profile_index < len(self.profiles))).all()
        ):
            raise ValueError(
                f"profile_index must be [{self.num_episodes}] ints in 0..{len(self.profiles) - 1} "
                f"(profiles {self.profiles}), got {profile_index!r}"
            )
        return self._fn(key, jnp.int32(first_index), jnp.asarray(profile_index))

    def lower(self, key: jax.Array):
        return self._fn.lower(key, jnp.int32(0), jnp.zeros((self.num_episodes,), jnp.int32))


def make_program(
    env,
    expert,
    num_episodes: int,
    steps: int | None = None,
    profile: "str | perturb_lib.PerturbProfile | tuple | None" = None,
    *,
    randomize: bool = True,
    record: bool = True,
    label_config: LabelConfig = LabelConfig(),
    exploration: ExplorationNoise = ExplorationNoise(),
    executor=None,
) -> SynthProgram:
    """Build the jitted synthesis program for `num_episodes` episodes of `steps` control steps.

    `profile` names a perturbation profile (`unitac_jax.sim.perturb.PROFILES`, or one of the env's own
    `profiles`; a PerturbProfile is taken as it is), or a tuple of them that
    the call's `profile_index` chooses from per episode (one compiled program for a clean/perturbed
    mix); None uses the env's. `record=False` leaves images and tactile out (success measurements).
    `exploration`: DART-style noise on the executed arm targets (`unitac_jax.data.exploration`); the
    episodes record the expert's clean actions, and `trace["exploration"]` [N, T, 7] the offsets.
    `executor`: a second expert for the same env (e.g. `make_expert(task, env, miss_offset=0.003)`) whose
    actions are the ones executed, while the episodes record `expert`'s action from every state it led
    to: structured exploration, where DART's noise is random (`trace["executor_phase"]` [N, T]). Success
    is the executed episode's. `trace["executed_differs"]` [N, T] marks the rows whose executed action was
    not the recorded one; `demonstrated_suffix` cuts an episode to the rows after the last of them.
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    steps = env.cfg.episode_steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if expert.env is not env:
        raise ValueError(f"expert {expert.name!r} was made for another env; build it with make_expert(task, env)")
    if executor is not None and executor.env is not env:
        raise ValueError(f"executor {executor.name!r} was made for another env; build it with make_expert(task, env)")
    single = isinstance(profile, (str, perturb_lib.PerturbProfile))
    names = (env.cfg.perturbation,) if profile is None else ((profile,) if single else tuple(profile))
    if not names:
        raise ValueError("profile: give a profile name or a non-empty tuple of names")
    profs = tuple(env.check_profile(p) for p in names)
    labeler = make_labeler(env, label_config)

    def run(key, first_index, profile_index):
        index = first_index + jnp.arange(num_episodes, dtype=jnp.int32)
        keys = jax.vmap(_episode_key, in_axes=(None, 0))(key, index)
        if randomize:
            k_models = jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(keys)
            fields = jax.vmap(lambda k: env.task.randomize(env.ids, env.mjx_model, k))(k_models)
            models = env.mjx_model.tree_replace(fields)
            in_axes = jax.tree_util.tree_map(lambda _: None, env.mjx_model).tree_replace({k: 0 for k in fields})
        else:
            models, in_axes = None, None
        rows, trace, final = rollout(
            env, expert, labeler, profs, steps, keys, models, in_axes, record, profile_index, exploration, executor
        )
        batch = episode_lib.EpisodeBatch(episodes=rows, length=jnp.full((num_episodes,), steps, jnp.int32))
        return SynthOutput(
            batch=batch, success=final.success, ever_success=final.ever_success, episode_index=index, trace=trace
        )

    return SynthProgram(
        env=env,
        expert=expert,
        num_episodes=num_episodes,
        steps=steps,
        profiles=names,
        randomize=randomize,
        record=record,
        _fn=jax.jit(run),
        exploration=exploration,
        executor=executor,
    )


def demonstrated_suffix(out: SynthOutput) -> tuple[SynthOutput, np.ndarray]:
    """Each episode of a host output cut to its *demonstrated* part: the rows after the last one whose
    executed action differed from the recorded one (`trace["executed_differs"]`), moved to the front, the
    rest padding (`length` shortened, `time_ns` restarted at 0). Returns (output, first kept row [N]);
    an episode that deviated up to its last row gets length 0 (drop it: `length` must be >= 1).

    Why: a policy is trained on action *chunks* (rows t..t+H-1) and executes them open loop. While an
    executor deviates, row t+k's label is the expert's correction from where the executor went next, not
    from where following row t's label would have gone, so a chunk that overlaps a deviation asks for the
    deviation and its correction at once. With the insertion
    expert's deliberate miss, the recorded target is far from the next executed joint state, and policies
    trained on the whole episodes wander beside the socket (docs/EXPERTS.md). After the last deviation the
    executed and the recorded actions are the same, so every chunk of the suffix is one the expert would
    have executed: a demonstration that starts in the deviated state.
    """
    if "executed_differs" not in (out.trace or {}):
        raise ValueError("demonstrated_suffix needs trace['executed_differs']: synthesise with an executor")
    differs = np.asarray(out.trace["executed_differs"], bool)
    n, t = differs.shape
    start = np.where(differs.any(axis=1), t - np.argmax(differs[:, ::-1], axis=1), 0).astype(np.int32)
    rows = np.minimum(start[:, None] + np.arange(t)[None, :], t - 1)
    take = lambda x: np.take_along_axis(np.asarray(x), rows.reshape(rows.shape + (1,) * (np.ndim(x) - 2)), axis=1)
    eps = jax.tree.map(take, out.batch.episodes)
    eps = dataclasses.replace(eps, time_ns=np.broadcast_to(episode_lib.control_times_ns(t), (n, t)).copy())
    length = np.minimum(np.asarray(out.batch.length), t - start).astype(np.int32)
    trace = {k: take(v) for k, v in out.trace.items()}
    batch = dataclasses.replace(out.batch, episodes=eps, length=length)
    return dataclasses.replace(out, batch=batch, trace=trace), start


def to_host(out: SynthOutput) -> SynthOutput:
    """Numpy copy of a program output with `time_ns` filled (int64 sim time of each control step)."""
    host = episode_lib.to_numpy(out)
    eps = host.batch.episodes
    n, t = np.shape(eps.proprio)[:2]
    times = np.broadcast_to(episode_lib.control_times_ns(t), (n, t)).copy()
    eps = dataclasses.replace(eps, time_ns=times)
    return dataclasses.replace(host, batch=dataclasses.replace(host.batch, episodes=eps))


def synthesize(
    env,
    expert,
    key: jax.Array,
    num_episodes: int,
    steps: int | None = None,
    profile: str | None = None,
    *,
    randomize: bool = True,
) -> episode_lib.EpisodeBatch:
    """Run the synthesis program once and return the EpisodeBatch as device arrays (time_ns = step index).

    For a host copy with real int64 times (what `episode.validate_batch` and the MCAP writer want) use
    `to_host(make_program(...)(key)).batch`.
    """
    return make_program(env, expert, num_episodes, steps, profile, randomize=randomize)(key).batch

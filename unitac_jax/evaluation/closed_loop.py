"""Closed-loop evaluation: a trained policy drives the MJX scene, batched over episodes.

Chunks come every `PolicyBundle.execute_steps` control steps (`--model.execute_steps`; by default
`schema.STEPS_PER_CHUNK` = 15, 2 Hz): the backbone plans an action chunk and, where the variant has them,
predicts future tactile latents, the first `execute_steps` rows are executed, and the controller corrects
every 30 Hz step with the real-time tactile field.  One jitted program per task runs every condition (perturbation
profile) at once: the batch is conditions × episodes, condition c's episode i reset from the same key
as every other condition's episode i (same scene, different pushes), then lax.scan over chunks →
lax.scan over control steps, vmapped env, batch-first model calls.  One program rather than one per
condition halves the MJX compile, which dominates a CPU run.  Success is the task's predicate at the
end of the episode (`ever` is also reported: the predicate held at some step).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from unitac_jax import schema
from unitac_jax._xla import exported_program, program_key
from unitac_jax.data.normstats import NormStats
from unitac_jax.evaluation import tcot_score
from unitac_jax.evaluation.stats import markdown_table, wilson_interval
from unitac_jax.models import inference
from unitac_jax.models.unitac import UniTacVLAConfig
from unitac_jax.policy.plan import (
    actions_from_unit,
    check_execute_steps,
    check_rtc,
    initial_tactile_history,
    normalize_obs,
    plan_chunk,
    policy_stats,
)
from unitac_jax.sim import perturb as perturb_lib
from unitac_jax.sim import stiction as stiction_lib


@dataclasses.dataclass(frozen=True)
class PolicyBundle:
    """What a closed-loop rollout needs besides the env: the model, its params and its normalisation."""

    cfg: UniTacVLAConfig
    params: Any
    norm: NormStats
    num_flow_steps: int = 10
    # control steps executed from each chunk before the next plan (`--model.execute_steps`)
    execute_steps: int = schema.STEPS_PER_CHUNK
    # real-time chunking: each plan inpainted to agree with the previous chunk (`policy.plan.plan_chunk`)
    realtime_chunking: bool = False
    rtc_frozen_steps: int = schema.CHUNK_SLACK_STEPS


def eval_reset_keys(key, per_condition: int, n_cond: int):
    """(reset keys [C * E], profile index [C * E], planning key) of an evaluation key: condition-major, and
    episode i of every condition reset from the same key (same scene, different pushes)."""
    k_reset, k_plan = jax.random.split(key)
    keys = jnp.tile(jax.random.split(k_reset, per_condition), (n_cond, 1))
    profile_index = jnp.repeat(jnp.arange(n_cond, dtype=jnp.int32), per_condition)
    return keys, profile_index, k_plan


@dataclasses.dataclass(frozen=True)
class Student:
    """A trained policy's 2 Hz plan and 30 Hz action on a batch of env states: the one program of the student
    that the closed-loop evaluation and the DAgger rollout (pipeline/dagger.py) both run, so the data DAgger
    aggregates come from the policy that evaluation measures. Build it with `make_student`."""

    policy: PolicyBundle
    stats: dict
    instruction: dict  # {"ids", "mask"} [B, L]
    hist_len: int
    execute_steps: int  # control steps executed from each chunk before the next plan
    rtc: dict  # real-time chunking's plan_chunk arguments ({"executed", "frozen"}); empty: off

    def initial_history(self, states):
        return initial_tactile_history(states.obs["tactile"], self.stats["tactile_scale"], self.hist_len)

    def plan(self, params, states, history, key, previous=None) -> dict:
        """The chunk {"actions" [B, H, 8] absolute-normalised, "future_latents"} planned from `states`; with
        real-time chunking on, inpainted to agree with `previous` ({"actions", "valid"}), the chunk in flight."""
        rtc = {"previous": previous, **self.rtc} if self.rtc and previous is not None else {}
        return plan_chunk(
            params,
            self.policy.cfg,
            self.stats,
            states.obs,
            self.instruction,
            key,
            self.policy.num_flow_steps,
            history if self.hist_len else None,
            **rtc,
        )

    def act(self, params, states, chunk, i) -> tuple[jax.Array, jax.Array]:
        """(normalised action [B, 8], raw joint targets [B, 8]) at step `i` of `chunk`: the controller's
        correction from the current tactile frame where the variant has one, else the chunk's row."""
        cfg = self.policy.cfg
        obs = normalize_obs(states.obs, self.stats)
        if cfg.use_controller:
            a = inference.controller_step(params, cfg, chunk["actions"], chunk["future_latents"], obs["tactile"], i)
        else:
            a = jnp.take(chunk["actions"], jnp.minimum(i, chunk["actions"].shape[1] - 1), axis=1)
        return a, actions_from_unit(a, self.stats)

    def observe(self, history, states):
        """The tactile history after a step (unchanged for variants without one)."""
        return self.observe_frame(history, states.obs["tactile"])

    def observe_frame(self, history, raw_tactile):
        """The tactile history after a step whose raw gel fields [B, ...] are `raw_tactile`."""
        if not self.hist_len:
            return history
        return jnp.concatenate([history[:, 1:], raw_tactile[:, None] / self.stats["tactile_scale"]], axis=1)


def make_student(policy: PolicyBundle, instr_ids: np.ndarray, instr_mask: np.ndarray, batch: int) -> Student:
    """The `Student` of `policy` for a batch of `batch` episodes of one instruction; checks the norm stats, the
    replanning cadence and the real-time chunking settings before anything compiles."""
    cfg = policy.cfg
    steps = check_execute_steps(policy.execute_steps, cfg.backbone.action_horizon)
    rtc = {}
    if policy.realtime_chunking:
        check_rtc(steps, policy.rtc_frozen_steps, cfg.backbone.action_horizon)
        rtc = {"executed": steps, "frozen": policy.rtc_frozen_steps}
    ids = jnp.broadcast_to(jnp.asarray(instr_ids, jnp.int32), (batch,) + np.shape(instr_ids))
    mask = jnp.broadcast_to(jnp.asarray(instr_mask, bool), (batch,) + np.shape(instr_mask))
    stats = policy_stats(policy.norm, cfg.action_space, cfg.backbone.action_horizon)
    hist_len = cfg.history_len if cfg.tactile_history == "ssm" else 0
    return Student(
        policy=policy,
        stats=stats,
        instruction={"ids": ids, "mask": mask},
        hist_len=hist_len,
        execute_steps=steps,
        rtc=rtc,
    )


def make_rollout(
    env,
    policy: PolicyBundle,
    instr_ids: np.ndarray,
    instr_mask: np.ndarray,
    num_episodes: int,
    conditions: Sequence[str] = ("clean",),
    trace: bool = False,
    media_episodes: int = 0,
    tcot: bool = False,
    program_cache: str | None = None,
) -> Rollout:
    """A function (params, key) -> per-episode results [C * E] of `num_episodes` closed-loop episodes
    of `env` under each of `conditions` ("<profile>[+<physics>...]": a perturbation profile name, optionally with
    evaluation-time physics randomisation, `condition_setups`), condition-major, same seeds per condition.

    With `trace`, the results also hold "trace/<name>" [C * E, steps]: every control step's progress measures
    (`progress_measures`: distance, lateral, height for point targets, coverage, in-hand error), the grasp (the
    commanded gripper opening, the weaker pad's normal force and, outside the adjust tasks, how far the held
    object has moved in the hand since reset), "trace/perturbed", and for point targets "trace/offset_mm"
    [C * E, steps, 3], the target-to-working-point vector.

    With `media_episodes` = n > 0, the first n episodes of every condition also keep what the policy saw at
    every step, "media/images" uint8 [C * n, steps, 2, H, W, 3] and "media/tactile" [C * n, steps, 2, Ht, Wt, 3]
    (raw fields, mm), for rollout videos; the other episodes keep none (the frames are large).

    With `tcot` (variants with a T-CoT head), every plan's generated T-CoT "tcot/ids", "tcot/mask" [C * E,
    chunks, L] and the sim's contact labels at the planned-from step, "tcot/label/<field>" [C * E, chunks, ...],
    for `evaluation.tcot_score`.

    The norm statistics and the instruction reach the program as arguments (`Rollout.cell`), not as constants,
    so policies of one shape (a study's cells and seeds) share one program and its compiled form. The program
    runs as jax.export exports it; with `program_cache` (a directory, e.g. `_xla.program_cache_dir()`) it is kept
    there (`_xla.exported_program`) and a later build of the same program, in this process or another, skips
    tracing."""
    from unitac_jax.data.synth import reset_episode

    if not conditions:
        raise ValueError("conditions: give at least one perturbation profile name, e.g. ('clean', 'default')")
    setups = condition_setups(env, conditions)
    profiles = tuple(prof for prof, _ in setups)
    n_cond = len(conditions)
    per_condition = num_episodes
    num_episodes = n_cond * per_condition
    cfg = policy.cfg
    student0 = make_student(policy, instr_ids, instr_mask, num_episodes)  # checked before any compile
    # Replanning cadence: each plan's first `execute_steps` rows are executed, the controller indexed by the row.
    steps_per_chunk = student0.execute_steps
    n_chunks = math.ceil(env.cfg.episode_steps / steps_per_chunk)
    n_media = min(media_episodes, per_condition)
    media_rows = jnp.asarray([c * per_condition + j for c in range(n_cond) for j in range(n_media)], jnp.int32)
    labeler = None
    if tcot and cfg.use_tcot and cfg.use_coarse:  # the text is generated only where the tactile predictor runs
        from unitac_jax.data.labels import make_labeler

        labeler = make_labeler(env)

    def rollout(params, cell, key):
        student = dataclasses.replace(student0, stats=cell["stats"], instruction=cell["instruction"])
        keys, profile_index, k_plan = eval_reset_keys(key, per_condition, n_cond)
        models, in_axes, shifts = condition_physics(env, setups, keys, per_condition)
        states = jax.vmap(lambda k, m, p, s: reset_episode(env, profiles, k, m, p, s), in_axes=(0, in_axes, 0, 0))(
            keys, models, profile_index, shifts
        )
        step_env = lambda s, a: jax.vmap(env.step, in_axes=(0, 0, in_axes))(s, a, models)
        grasp0 = in_hand_offset(jax.vmap(env.privileged)(states))
        turn0 = in_hand_rotation(env, states) if trace else None
        history = student.initial_history(states)
        # the labeler's carry: the object's place in the hand a control step ago (its slip speed)
        in_hand = jax.vmap(labeler.init)(states) if labeler is not None else jnp.zeros((num_episodes,))

        def control_step(carry, i):
            states, history, chunk, in_hand = carry
            if labeler is not None:
                in_hand = jax.vmap(labeler.init)(states)
            seen = states.obs  # the raw observation this step's action is chosen from
            before = _object_pos(env, states)
            a, action = student.act(params, states, chunk, i)
            states = step_env(states, action.astype(jnp.float32))
            history = student.observe(history, states)
            metrics = {
                "residual": jnp.mean(jnp.abs(a - jnp.take(chunk["actions"], i, axis=1)), axis=-1),  # [E]
                "perturbed": perturb_lib.pushed(states.perturb),  # [E]: a push on object or hand, or a fixture bump
                # Physics sanity: how far the manipulated object moved in one 33 ms control step (a held part
                # moves millimetres; tens of centimetres means the solver launched it).
                "object_jump": jnp.linalg.norm(_object_pos(env, states) - before, axis=-1),
            }
            priv = jax.vmap(env.privileged)(states)
            offset = target_offset(env, priv)
            if offset is not None:  # closest approach: a policy that got there and lost it is not one that never came
                metrics["target_distance"] = jnp.linalg.norm(offset, axis=-1)
            if n_media:  # what the policy saw before this step's action, for the traced episodes only
                metrics["media/images"] = seen["images"][media_rows]
                metrics["media/tactile"] = seen["tactile"][media_rows]
            if trace:
                metrics.update({f"trace/{k}": v for k, v in progress_measures(env, states, priv).items()})
                # The grasp, to tell where a held part slips: while carried, or when pressed on the target.
                metrics["trace/grip_command_mm"] = 1e3 * action[:, -1]
                metrics["trace/grip_force_n"] = jnp.min(priv["pad_wrench"][:, :, 2], axis=-1)
                if env.task.category != "adjust":
                    metrics["trace/in_hand_shift_mm"] = 1e3 * jnp.linalg.norm(in_hand_offset(priv) - grasp0, axis=-1)
                    metrics["trace/in_hand_turn_deg"] = rotation_angle_deg(turn0, in_hand_rotation(env, states))
                # what loads the grasp: the part's own contact with the fixture or surface, and with the stick-slip
                # element on, the grasp's load as fractions of its tangential and torsional Coulomb limits
                metrics["trace/task_force_n"] = priv["contact_force"]
                if env.stiction_ids is not None:
                    load = jax.vmap(stiction_lib.load_fraction)(states.data)
                    metrics["trace/grasp_load_force"] = load[:, 0]
                    metrics["trace/grasp_load_torque"] = load[:, 1]
                if offset is not None:  # the vector too: which way the policy moves, not only how far off it is
                    metrics["trace/offset_mm"] = 1e3 * offset
            return (states, history, chunk, in_hand), metrics

        def plan_step(carry, k):
            states, history, previous, in_hand = carry
            chunk = student.plan(params, states, history, k, previous)
            plan_metrics = {}
            if labeler is not None:  # what the sim says at the step the T-CoT was generated from
                _, labels = jax.vmap(labeler, in_axes=(0, 0, in_axes))(in_hand, states, models)
                plan_metrics = {"tcot/ids": chunk["tcot_ids"], "tcot/mask": chunk["tcot_mask"]}
                plan_metrics.update(
                    {f"tcot/label/{f.name}": getattr(labels, f.name) for f in dataclasses.fields(labels)}
                )
            (states, history, _, in_hand), metrics = jax.lax.scan(
                control_step, (states, history, chunk, in_hand), jnp.arange(steps_per_chunk)
            )
            previous = {"actions": chunk["actions"], "valid": jnp.ones_like(previous["valid"])}
            return (states, history, previous, in_hand), {**metrics, **plan_metrics}

        # the chunk planned before the current one, for real-time chunking (none before the first plan)
        h = cfg.backbone.action_horizon
        previous = {
            "actions": jnp.zeros((num_episodes, h, cfg.backbone.action_dim)),
            "valid": jnp.zeros(num_episodes, bool),
        }
        (states, _, _, _), metrics = jax.lax.scan(
            plan_step, (states, history, previous, in_hand), jax.random.split(k_plan, n_chunks)
        )
        perturbed = metrics["perturbed"]  # [chunks, steps, E]
        shift = {}
        if env.task.category != "adjust":  # adjusting slides the object in the hand on purpose
            end = in_hand_offset(jax.vmap(env.privileged)(states))
            shift["in_hand_shift_mm"] = 1e3 * jnp.linalg.norm(end - grasp0, axis=-1)
        return {
            **progress_measures(env, states),
            **shift,
            "success": states.success,
            "ever_success": states.ever_success,
            "bad_actions": states.n_bad_actions,
            "perturbed_steps": jnp.sum(perturbed.reshape(-1, num_episodes), axis=0),
            "sim_errors": states.n_sim_errors,
            "max_object_jump_mm": 1e3 * jnp.max(metrics["object_jump"].reshape(-1, num_episodes), axis=0),
            "first_jump_step": jnp.argmax(metrics["object_jump"].reshape(-1, num_episodes) > LAUNCH_JUMP_M, axis=0),
            "mean_residual": jnp.mean(metrics["residual"].reshape(-1, num_episodes), axis=0),
            **(
                {"min_target_distance_mm": 1e3 * jnp.min(metrics["target_distance"].reshape(-1, num_episodes), axis=0)}
                if "target_distance" in metrics
                else {}
            ),
            **(
                {
                    k: jnp.swapaxes(v.reshape((-1, num_episodes) + v.shape[3:]), 0, 1)
                    for k, v in metrics.items()
                    if k.startswith("trace/")
                }
            ),
            **({"trace/perturbed": perturbed.reshape(-1, num_episodes).T} if trace else {}),
            **{
                k: jnp.swapaxes(v.reshape((-1, n_media * n_cond) + v.shape[3:]), 0, 1)
                for k, v in metrics.items()
                if k.startswith("media/")
            },
            **{
                k: jnp.swapaxes(v, 0, 1) for k, v in metrics.items() if k.startswith("tcot/")
            },  # [chunks, E] -> [E, chunks]
        }

    # What the program closes over besides its arguments (the code version is added to it): its cache key.
    key_parts = {
        "env": _env_fingerprint(env),
        "conditions": [repr(s) for s in setups],
        "model": repr(cfg),
        "student": repr((policy.num_flow_steps, student0.execute_steps, student0.rtc, student0.hist_len)),
        "episodes": per_condition,
        "trace": trace,
        "media": n_media,
        "tcot": labeler is not None,
    }
    cell = {"stats": student0.stats, "instruction": student0.instruction}
    return Rollout(jax.jit(rollout), cell, key_parts, program_cache)


@dataclasses.dataclass(eq=False)  # hashed by identity, as a function is (jax caches traces by function)
class Rollout:
    """`make_rollout`'s program: called as (params, key), it runs `program` (params, cell, key) on the policy's
    per-cell inputs `cell` ({"stats": `policy_stats`, "instruction": {"ids", "mask"} [C * E, L]}), as jax.export
    exports it (`_xla.exported_program`), kept in `cache_dir` where one is given: one module, with the cache or
    without. `program` itself is the traced function, for inspecting its jaxpr."""

    program: Any  # jitted (params, cell, key) -> results
    cell: dict
    key_parts: dict
    cache_dir: str | None = None

    def resolved(self, params, key):
        """The exported program to run on (params, self.cell, key), read from the cache where it is there."""
        args = (params, self.cell, key)
        return exported_program("closed_loop", self.program, args, program_key(self.key_parts, args), self.cache_dir)

    def __call__(self, params, key):
        return self.resolved(params, key)(params, self.cell, key)

    def lower(self, params, key):
        return self.resolved(params, key).lower(params, self.cell, key)


def _env_fingerprint(env) -> dict:
    """What an env's programs depend on beyond the code: its config, task and model (a hash of the MuJoCo model's
    binary form, which the MJX model's static fields come from, and of the MJX model's arrays)."""
    import hashlib

    import mujoco

    h = hashlib.sha256()
    buf = np.zeros(mujoco.mj_sizeModel(env.mj_model), np.uint8)
    mujoco.mj_saveModel(env.mj_model, None, buf)
    h.update(buf.tobytes())
    for x in jax.tree.leaves(env.mjx_model):  # the treedef's text holds object addresses: not hashed
        a = np.asarray(x)
        h.update(f"{a.shape}{a.dtype}".encode() + a.tobytes())
    return {"task": env.task.name, "cfg": repr(env.cfg), "model": h.hexdigest()}


PHYSICS_KEY = 0x9A75  # folded into an episode's reset key for its evaluation-time physics


def condition_setups(env, conditions: Sequence[str]) -> tuple[tuple[Any, tuple[str, ...]], ...]:
    """Per condition "<profile>[+<physics>...]": (its PerturbProfile, resolved by `env` with the env's user
    profiles and checked against the task's phases; its physics randomisation kinds)."""

    out = []
    for c in conditions:
        name, kinds = perturb_lib.split_condition(c)
        out.append((env.check_profile(name), kinds))
    return tuple(out)


def condition_physics(env, setups, keys, per_condition: int):
    """(models, in_axes, fixture shifts [C * E, 3]) of the conditions' physics randomisation; episode i of
    every condition with the same kinds gets the same draw (from its reset key). Without any, the nominal
    model closed over (None, None) and zero shifts."""
    n = keys.shape[0]
    if not any(kinds for _, kinds in setups):
        return None, None, jnp.zeros((n, 3))
    k_phys = jax.vmap(lambda k: jax.random.fold_in(k, PHYSICS_KEY))(keys)
    parts = [
        jax.vmap(env.physics_variation, in_axes=(0, None))(k_phys[c * per_condition : (c + 1) * per_condition], kinds)
        for c, (_, kinds) in enumerate(setups)
    ]
    fields = jax.tree.map(lambda *xs: jnp.concatenate(xs), *[f for f, _ in parts])
    shifts = jnp.concatenate([s for _, s in parts])
    models = env.mjx_model.tree_replace(fields)
    in_axes = jax.tree_util.tree_map(lambda _: None, env.mjx_model).tree_replace({k: 0 for k in fields})
    return models, in_axes, shifts


def condition_record(env, condition: str) -> dict:
    """What a results row records of its condition: the profile's full parameters and the physics
    randomisation with its ranges."""
    from unitac_jax.sim import env as env_lib

    ((prof, kinds),) = condition_setups(env, (condition,))
    record = {"profile": perturb_lib.describe(prof), "physics": list(kinds)}
    if kinds:
        record["physics_ranges"] = {
            "scale_band": list(env_lib.EVAL_SCALE_BAND),
            "fixture_shift_m": list(env_lib.EVAL_FIXTURE_SHIFT_M),
            "fixture_yaw_rad": list(env_lib.EVAL_FIXTURE_YAW_RAD),
        }
    return record


LAUNCH_JUMP_M = 0.05  # an object that moves more than 5 cm in one control step (1.5 m/s) was launched
# A held part whose place in the hand moved this far between reset and the episode's end slipped in the
# grasp (pressed onto a socket top or floor, MuJoCo's soft friction lets a plug creep up through the pads)
# or out of it; the plugs are 34 mm long, the pads 25 mm wide.
SLIP_SHIFT_M = 0.01


def in_hand_offset(priv) -> jax.Array:
    """[E, 3] the held object's position in the TCP frame, from batched privileged state: constant while the
    grasp holds, whatever the arm does."""
    r = priv["tcp_mat"].reshape(priv["object_pos"].shape[:-1] + (3, 3))
    return jnp.einsum("eji,ej->ei", r, priv["object_pos"] - priv["tcp_pos"])


def in_hand_rotation(env, states) -> jax.Array:
    """[E, 3, 3] the held object's orientation in the TCP frame: constant while the grasp holds."""
    body, tcp = env.task.held_body(env.ids), env.tcp_site

    def one(d):
        return d.site_xmat[tcp].reshape(3, 3).T @ d.xmat[body].reshape(3, 3)

    return jax.vmap(one)(states.data)


def rotation_angle_deg(r0: jax.Array, r1: jax.Array) -> jax.Array:
    """[E] the angle (degrees) of the rotation from r0 to r1 ([E, 3, 3] each)."""
    cos = (jnp.einsum("eij,eij->e", r0, r1) - 1.0) / 2.0
    return jnp.degrees(jnp.arccos(jnp.clip(cos, -1.0, 1.0)))


def _object_pos(env, states) -> jax.Array:
    return jax.vmap(lambda d: d.xpos[env.task.held_body(env.ids)])(states.data)


def target_offset(env, priv) -> jax.Array | None:
    """[E, 3] metres from the task's target to the manipulated part's working point (the insertion tip,
    else the object), from the batched privileged state `priv`, for the tasks whose goal is a point in space
    (insertion, assembly); None for the wiping tasks (a path of waypoints) and the in-hand adjustment tasks
    (a pose in the hand)."""
    if env.task.category == "adjust":
        return None
    point = priv.get("tip_pos", priv.get("object_pos"))
    if point is None or "target_pos" not in priv or "covered" in priv:
        return None
    return point - priv["target_pos"]


def progress_measures(env, states, priv=None) -> dict[str, jax.Array]:
    """How close each episode came, for policies that fail the binary predicate: for point-target tasks the
    distance (mm) from the working point to the target at the end, split into its horizontal part and its
    height above the target (negative: below it, i.e. inserted); for wiping tasks the fraction of waypoints
    covered; for the in-hand adjustment tasks, whose target is a pose in the hand, |measure − target| in the
    task's own unit (pencil mm of slide, tube degrees). `priv`: the states' batched privileged state, when the
    caller has it already."""
    priv = jax.vmap(env.privileged)(states) if priv is None else priv
    out = {}
    if env.task.category == "adjust":
        out["final_measure_error"] = env.task.measure_scale * jnp.abs(priv["measure"] - priv["target"])
    offset = target_offset(env, priv)
    if offset is not None:
        out["final_target_distance_mm"] = 1e3 * jnp.linalg.norm(offset, axis=-1)
        out["final_lateral_mm"] = 1e3 * jnp.linalg.norm(offset[:, :2], axis=-1)
        out["final_height_mm"] = 1e3 * offset[:, 2]
    if "covered" in priv:
        out["covered_fraction"] = jnp.mean(priv["covered"].astype(jnp.float32), axis=-1)
    return out


def evaluate(
    make_env_fn,
    tasks: Sequence[str],
    conditions: Sequence[str],
    policy: PolicyBundle,
    instructions: dict[str, tuple[np.ndarray, np.ndarray]],
    episodes_per_task: int,
    seed: int,
    label: str = "",
    trace_episodes: int = 0,
    trace_dir: str | None = None,
    video_episodes: int = 0,
    decode_text=None,
    program_cache: str | None = None,
) -> list[dict]:
    """Success per (task, condition) with 95% Wilson intervals. Same seeds for every condition of a task.

    With `trace_episodes` > 0 and a `trace_dir`, the first that many episodes of every condition are traced
    step by step: `trace_<task>.npz` (arrays [conditions, episodes, steps], plus success [conditions,
    episodes]) and `trace_<task>.png`, the progress measures over time. With `video_episodes` > 0 and a
    `trace_dir`, the first that many episodes of every condition are also written as rollout videos,
    `videos/<task>_<condition>_ep<i>_<success|failure>.gif` (evaluation.video). With `decode_text` (token ids
    -> text, the run's tokenizer) and a variant with a T-CoT head, every plan's generated T-CoT is scored against
    the sim's contact labels at the step it was generated from (`evaluation.tcot_score`): each row's
    "tcot_score". `program_cache`: `make_rollout`'s."""
    rows = []
    conditions = tuple(conditions)
    e = episodes_per_task
    n_trace = min(trace_episodes, e) if trace_dir else 0
    n_video = min(video_episodes, e) if trace_dir else 0
    for ti, task in enumerate(tasks):
        env = make_env_fn(task)
        ids, mask = instructions[task]
        fn = make_rollout(
            env,
            policy,
            ids,
            mask,
            e,
            conditions,
            trace=n_trace > 0 or n_video > 0,
            media_episodes=n_video,
            tcot=decode_text is not None,
            program_cache=program_cache,
        )
        t0 = time.perf_counter()
        out_all = jax.device_get(fn(policy.params, jax.random.PRNGKey(seed + ti)))
        wall = time.perf_counter() - t0
        traces = {k: out_all.pop(k) for k in [k for k in out_all if k.startswith("trace/")]}
        media = {k: out_all.pop(k) for k in [k for k in out_all if k.startswith("media/")]}
        tcot = {k[5:]: out_all.pop(k) for k in [k for k in out_all if k.startswith("tcot/")]}
        if n_trace:
            _write_trace(trace_dir, task, conditions, label, traces, out_all["success"], e, n_trace)
        if n_video:
            _write_videos(trace_dir, task, conditions, label, media, traces["trace/perturbed"], out_all["success"], e)
        for ci, condition in enumerate(conditions):
            out = {k: v[ci * e : (ci + 1) * e] for k, v in out_all.items()}
            succ = int(np.sum(out["success"]))
            lo, hi = wilson_interval(succ, episodes_per_task)
            launched = out["max_object_jump_mm"] > 1e3 * LAUNCH_JUMP_M
            rows.append(
                {
                    "policy": label,
                    "task": task,
                    "condition": condition,
                    "episodes": episodes_per_task,
                    "successes": succ,
                    "success_rate": succ / episodes_per_task,
                    "ci95_low": lo,
                    "ci95_high": hi,
                    "ever_success_rate": float(np.mean(out["ever_success"])),
                    "mean_perturbed_steps": float(np.mean(out["perturbed_steps"])),
                    "mean_residual": float(np.mean(out["mean_residual"])),
                    "wall_s": wall / len(conditions),
                    "episodes_with_sim_errors": int(np.sum(out["sim_errors"] > 0)),
                    "episodes_object_launched": int(np.sum(launched)),
                    "median_max_object_jump_mm": float(np.median(out["max_object_jump_mm"])),
                    **condition_record(env, condition),
                    # per scene, in seed order: what a paired comparison on the same scenes reads (stats.compare)
                    "episode_success": [int(x) for x in np.asarray(out["success"])],
                }
            )
            if tcot:
                rows[-1]["tcot_score"] = score_generated_tcot(
                    {k: v[ci * e : (ci + 1) * e] for k, v in tcot.items()}, decode_text
                )
            if "in_hand_shift_mm" in out:
                rows[-1]["episodes_grasp_slipped"] = int(np.sum(out["in_hand_shift_mm"] > 1e3 * SLIP_SHIFT_M))
                rows[-1]["median_in_hand_shift_mm"] = float(np.median(out["in_hand_shift_mm"]))
            if launched.any():
                print(
                    f"[eval] warning: {task} {condition}: the object moved > {100 * LAUNCH_JUMP_M:.0f} cm in one control "
                    f"step in {int(launched.sum())}/{e} episodes (first at control steps "
                    f"{sorted(set(int(x) for x in out['first_jump_step'][launched]))[:5]}): a physics launch, not a policy "
                    "outcome; their distances are not meaningful"
                )
            for key in (
                "final_target_distance_mm",
                "final_lateral_mm",
                "final_height_mm",
                "min_target_distance_mm",
                "covered_fraction",
                "final_measure_error",
            ):
                if key in out:
                    rows[-1][f"median_{key}"] = float(np.median(out[key]))
            if "final_measure_error" in out:
                rows[-1]["measure_unit"] = env.task.measure_unit
            print(
                f"[eval] {label} {task} {condition}: {succ}/{episodes_per_task} "
                f"({100 * succ / episodes_per_task:.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%)  {wall:.1f}s"
            )
    return rows


def score_generated_tcot(tcot: dict, decode_text) -> dict:
    """`tcot_score.flat_scores` of every plan's generated T-CoT ("ids", "mask" [E, chunks, L]) against the labels
    at its step ("label/<field>" [E, chunks, ...]), texts decoded with `decode_text`."""
    ids, mask = np.asarray(tcot["ids"]), np.asarray(tcot["mask"])
    n_ep, n_plan = ids.shape[:2]
    texts, labels = [], []
    for ep in range(n_ep):
        for c in range(n_plan):
            texts.append(decode_text(ids[ep, c][mask[ep, c]]))
            labels.append({k[6:]: np.asarray(v[ep, c]) for k, v in tcot.items() if k.startswith("label/")})
    return tcot_score.flat_scores(tcot_score.score_texts(texts, labels))


def _write_trace(
    out_dir: str, task: str, conditions: Sequence[str], label: str, traces: dict, success, per_condition: int, n: int
) -> None:
    from unitac_jax.evaluation.plots import plot_traces

    def first_n(x):  # [C * E, ...] condition-major -> [C, n, ...]
        x = np.asarray(x)
        return x.reshape((len(conditions), per_condition) + x.shape[1:])[:, :n]

    arrays = {k.split("/", 1)[1].removeprefix("final_"): first_n(v) for k, v in traces.items()}
    arrays["success"] = first_n(success)
    os.makedirs(out_dir, exist_ok=True)
    np.savez_compressed(os.path.join(out_dir, f"trace_{task}.npz"), conditions=np.array(conditions), **arrays)
    plot_traces(
        arrays,
        conditions,
        os.path.join(out_dir, f"trace_{task}.png"),
        title=f"{label} {task}: first {n} episodes per condition",
        dt=1.0 / schema.CONTROL_HZ,
    )


def _write_videos(out_dir, task, conditions, label, media, perturbed, success, per_condition: int) -> None:
    from unitac_jax.evaluation.video import write_gif

    n = media["media/images"].shape[0] // len(conditions)
    for ci, condition in enumerate(conditions):
        for j in range(n):
            row, ep = ci * n + j, ci * per_condition + j
            outcome = "success" if success[ep] else "failure"
            write_gif(
                os.path.join(out_dir, "videos", f"{task}_{condition}_ep{j}_{outcome}.gif"),
                media["media/images"][row],
                media["media/tactile"][row],
                perturbed[ep],
                title=f"{label} {task} {condition} ep {j}: {outcome}",
            )


def _progress_cell(r: dict) -> str:
    if "median_final_target_distance_mm" in r:
        cell = f"{r['median_final_target_distance_mm']:.1f} mm to target"
        if "median_min_target_distance_mm" in r:
            cell += f" (closest {r['median_min_target_distance_mm']:.1f})"
        if r.get("episodes_grasp_slipped"):
            cell += f"; {r['episodes_grasp_slipped']} slipped ≥ 1 cm in the hand"
        return cell
    if "median_covered_fraction" in r:
        return f"{100 * r['median_covered_fraction']:.0f}% covered"
    if "median_final_measure_error" in r:
        return f"{r['median_final_measure_error']:.1f} {r['measure_unit']} from target"
    return ""


def success_table(rows: list[dict]) -> str:
    shown = [
        dict(
            r,
            success=f"{100 * r['success_rate']:.0f}% ({r['successes']}/{r['episodes']})",
            ci95=f"{100 * r['ci95_low']:.0f}–{100 * r['ci95_high']:.0f}%",
            median_progress=_progress_cell(r),
        )
        for r in rows
    ]
    table = markdown_table(shown, ["policy", "task", "condition", "success", "ci95", "median_progress"])
    scored = [r for r in rows if r.get("tcot_score")]
    if scored:  # the generated T-CoT against the sim's labels, per field (n: texts scored, one per plan)
        fields = ("stage", "intensity_level", "slip_risk", "dominant", "all_correct")
        cells = [
            {
                "policy": r["policy"],
                "task": r["task"],
                "condition": r["condition"],
                "texts": r["tcot_score"]["n"],
                **{f: f"{100 * r['tcot_score'][f]:.0f}%" for f in fields if f in r["tcot_score"]},
            }
            for r in scored
        ]
        table += "\n\nT-CoT accuracy against the sim's labels (one text per plan):\n\n"
        table += markdown_table(cells, ["policy", "task", "condition", "texts", *fields])
    return table


def write_results(rows: list[dict], out_dir: str, name: str = "eval") -> tuple[str, str]:
    """`name`.json (the rows), `name`.md (the success table) and `name`.png (success bars with 95% CIs)."""
    from unitac_jax.evaluation.plots import plot_success

    os.makedirs(out_dir, exist_ok=True)
    jpath = os.path.join(out_dir, f"{name}.json")
    mpath = os.path.join(out_dir, f"{name}.md")
    with open(jpath, "w") as f:
        json.dump(rows, f, indent=2)
    with open(mpath, "w") as f:
        f.write(success_table(rows) + "\n")
    if rows:
        plot_success(rows, os.path.join(out_dir, f"{name}.png"))
    return jpath, mpath

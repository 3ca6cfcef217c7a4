"""The 30 Hz control loop with 2 Hz chunk inference overlapped in a background thread.

Timing model (docs/RUNTIME.md §Loop): tick k is scheduled at t0 + k/30 s. At each tick the loop reads an
observation, runs the controller on the active chunk at index ``k - origin`` (origin = the tick whose
observation produced the chunk, so action i of a chunk always targets tick origin + i), sends the joint
targets, and logs. Every ``execute_steps`` ticks (the artefact's ``rates.steps_per_chunk``, the cadence the
policy was evaluated at; ``control_hz / chunk_hz`` = 15 by default) a new chunk is requested from a worker thread
with the current observation; it becomes active at the first tick after it is ready, and since it is
indexed from its own origin, the ticks it took to compute are skipped rather than replayed late. If a
chunk has not arrived by the time the active one runs out, the controller holds the last action of the
active chunk ("starved" ticks). A chunk of H actions covers the time until its successor arrives only if
H >= control_hz/chunk_hz + (inference latency in ticks) + 1; with H = 15 at 2 Hz / 30 Hz (the schema's
default) every cycle holds for a tick or more, and the report says so (``starved_ticks``, ``notes``).
The deadline monitor counts ticks whose work ended after the next tick's
scheduled start (overruns), measures start jitter, and drops whole periods that were missed instead of
bursting catch-up commands at the arm. With ``realtime=False`` (offline, e.g. a simulator stepped as fast as
it goes) the swap does not depend on thread timing: a chunk requested at tick k becomes active at tick k + 1,
the loop waiting for it there if need be, so identical runs send identical targets. A non-finite action is
never sent: the last finite command is repeated and the tick counted (``held_nonfinite_actions``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time
from typing import Any, Callable, Mapping, Protocol, runtime_checkable

import numpy as np

from unitac_jax import schema
from unitac_jax.schema import ObsSpec


@runtime_checkable
class Robot(Protocol):
    """What the loop needs from an arm (real or simulated). Observations are unbatched, raw units."""

    obs_spec: ObsSpec

    def read_observation(self) -> Mapping[str, np.ndarray]:
        """{"images": u8[2,Hi,Wi,3], "tactile": f32[2,Ht,Wt,3], "proprio": f32[16]} — the latest sample."""

    def send_joint_targets(self, action: np.ndarray) -> None:
        """f32[8] joint-position targets (7 arm joints in rad, gripper opening in m)."""

    def clock_ns(self) -> int:
        """The robot's timestamp clock in ns (sim time for a simulator), used to stamp logs."""

    # Optional: ``step_extras() -> dict`` with what the logger cannot get from observations (contact labels,
    # pad wrenches, perturbations) for the observation just read; ``success() -> bool``.


class SessionLogger(Protocol):
    def log_step(
        self,
        timestamp_ns: int,
        obs: Mapping[str, np.ndarray],
        action: np.ndarray,
        extras: Mapping[str, Any] | None = None,
    ) -> None: ...

    def log_chunk(self, timestamp_ns: int, actions: np.ndarray, future_latents: np.ndarray) -> None: ...

    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    duration_s: float = 10.0
    control_hz: int = schema.CONTROL_HZ
    chunk_hz: int = schema.CHUNK_HZ
    realtime: bool = True  # False: no sleeping between ticks, chunk swaps at fixed ticks (offline, deterministic)
    seed: int = 0  # chunk rng keys are drawn from this seed, so a session is reproducible
    # Ticks executed from each chunk before the next is requested. None: the policy's `execute_steps` (a loaded
    # artefact's manifest), else control_hz // chunk_hz. The artefact's is what evaluation measured.
    execute_steps: int | None = None

    def __post_init__(self):
        if self.control_hz <= 0 or self.chunk_hz <= 0 or self.control_hz % self.chunk_hz:
            raise ValueError(
                f"control_hz ({self.control_hz}) must be a positive multiple of chunk_hz ({self.chunk_hz})"
            )
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if self.execute_steps is not None and not (isinstance(self.execute_steps, int) and self.execute_steps >= 1):
            raise ValueError(f"execute_steps must be a positive int or None, got {self.execute_steps!r}")

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration_s * self.control_hz))

    @property
    def steps_per_chunk(self) -> int:
        return self.control_hz // self.chunk_hz

    def ticks_per_chunk(self, policy: Any = None) -> int:
        """Ticks between chunk requests: `execute_steps`, else the policy's, else control_hz // chunk_hz."""
        if self.execute_steps is not None:
            return self.execute_steps
        return int(getattr(policy, "execute_steps", None) or self.steps_per_chunk)


def _stats_ms(values_s: list[float]) -> dict[str, float]:
    if not values_s:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan"), "mean": float("nan")}
    a = np.asarray(values_s) * 1e3
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


class DeadlineMonitor:
    """Records per-tick timing against the fixed 30 Hz schedule and summarises it."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.start_jitter: list[float] = []
        self.work: list[float] = []
        # controller step times, split by whether a chunk was computing when the step was issued
        self.control_chunk_in_flight: list[float] = []
        self.control_chunk_idle: list[float] = []
        self.robot_read: list[float] = []
        self.robot_send: list[float] = []
        self.logging: list[float] = []
        self.overruns = 0
        self.missed_ticks = 0
        self.worst_lateness_s = 0.0

    def record(
        self,
        scheduled: float,
        start: float,
        end: float,
        control_s: float,
        read_s: float,
        send_s: float,
        log_s: float,
        chunk_in_flight: bool = False,
    ) -> None:
        self.start_jitter.append(start - scheduled)
        self.work.append(end - start)
        (self.control_chunk_in_flight if chunk_in_flight else self.control_chunk_idle).append(control_s)
        self.robot_read.append(read_s)
        self.robot_send.append(send_s)
        self.logging.append(log_s)
        lateness = end - (scheduled + self.period_s)
        if lateness > 0:
            self.overruns += 1
            self.worst_lateness_s = max(self.worst_lateness_s, lateness)

    def next_schedule(self, scheduled: float, now: float) -> float:
        """The next tick's start; whole periods already past are dropped (and counted), not replayed."""
        nxt = scheduled + self.period_s
        if now > nxt + self.period_s:
            skipped = math.floor((now - nxt) / self.period_s)
            self.missed_ticks += skipped
            nxt += skipped * self.period_s
        return nxt


@dataclasses.dataclass
class LoopReport:
    ticks: int
    wall_s: float
    control_hz: int
    chunk_hz: float  # control_hz / steps_per_chunk: the chunks requested per second
    steps_per_chunk: int  # ticks executed from each chunk before the next was requested
    overruns: int
    missed_ticks: int
    worst_lateness_ms: float
    start_jitter_ms: dict
    tick_work_ms: dict
    controller_ms: dict
    # controller_ms split by whether a chunk inference was still running when the step was issued: on one GPU
    # the two share a compute stream, so a step behind a chunk waits for its kernels (docs/RUNTIME.md)
    controller_ms_chunk_in_flight: dict
    controller_ms_chunk_idle: dict
    robot_read_ms: dict
    robot_send_ms: dict
    logging_ms: dict
    chunks: int
    chunk_latency_ms: dict
    chunk_overruns: int  # chunk inferences slower than one chunk period (steps_per_chunk ticks)
    starved_ticks: int  # ticks that held the last action because no fresh chunk had arrived
    nonfinite_observations: int  # ticks whose tactile or proprio held a NaN/inf
    held_nonfinite_actions: int  # ticks whose computed action was non-finite: the last finite command was re-sent
    chunk_age_at_swap_ticks: dict  # how many ticks old a chunk's observation was when it became active
    notes: list  # plain-language findings, e.g. an action horizon too short for the chunk period
    warmup_s: float  # first observation + first chunk + first controller call (includes any compilation)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def achieved_hz(self) -> float:
        return self.ticks / self.wall_s if self.wall_s > 0 else float("nan")


def _batched(obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v)[None] for k, v in obs.items()}


def _finished_latency(future: concurrent.futures.Future | None) -> float | None:
    """The latency of the chunk still pending when the loop ended, if it finished and did not fail. A chunk
    requested on one of the last ticks may still wait in the executor's queue when the loop shuts it down, and
    the shutdown cancels it: a cancelled future's exception() raises instead of returning."""
    if future is None or not future.done() or future.cancelled() or future.exception() is not None:
        return None
    return future.result()[-1]  # (out, staged, latency)


def run_control_loop(
    policy: Any,
    robot: Robot,
    instruction_ids: np.ndarray,
    config: LoopConfig = LoopConfig(),
    logger: SessionLogger | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopReport:
    """Drive ``robot`` with ``policy`` (a runtime.Policy, or anything with its chunk/control methods)."""
    spec = getattr(policy, "obs_spec", None)
    if spec is not None and getattr(robot, "obs_spec", spec) != spec:
        raise schema.SchemaError(f"robot provides {robot.obs_spec}, the policy expects {spec}")
    ids = np.asarray(instruction_ids, np.int32)
    if ids.ndim != 1:
        raise schema.SchemaError(f"instruction_ids must be i32[L] for one robot, got shape {ids.shape}")
    ids = ids[None]
    period = 1.0 / config.control_hz
    every = config.ticks_per_chunk(policy)
    chunk_period = every * period
    rng_stream = np.random.default_rng(config.seed)
    monitor = DeadlineMonitor(period)
    chunk_latencies: list[float] = []
    swap_ages: list[int] = []
    starved = 0
    nonfinite_obs = 0
    held_nonfinite = 0
    last_sent = None

    # A runtime.Policy keeps each chunk on the controller's device (`stage_for_control`, done in the chunk's
    # thread), so a tick copies only its tactile frame there; other policies (a server client, a test
    # double) get the numpy arrays every tick.
    stage = getattr(policy, "stage_for_control", None)

    def infer_chunk(obs_b: dict[str, np.ndarray], key: np.ndarray) -> tuple[dict[str, np.ndarray], Any, float]:
        t = clock()
        out = policy.chunk(obs_b, ids, key)
        staged = stage(out["actions"], out["future_latents"]) if stage is not None else None
        return out, staged, clock() - t

    def control(staged: Any, actions: np.ndarray, latents: np.ndarray, tactile: np.ndarray, step_idx: int):
        if staged is not None:
            return policy.control(staged.actions, staged.future_latents, tactile, staged.step_indices[step_idx])
        return policy.control(actions, latents, tactile, np.array([step_idx], np.int32))

    def next_key() -> np.ndarray:
        return rng_stream.integers(0, 2**32, (2,), dtype=np.uint32)

    # The first chunk is computed before the clock starts: no arm should move before it has a plan.
    t_warm = clock()
    obs = robot.read_observation()
    schema.check_obs(obs, spec or robot.obs_spec, where="robot observation")
    first, active_staged, _ = infer_chunk(_batched(obs), next_key())
    control(active_staged, first["actions"], first["future_latents"], _batched(obs)["tactile"], 0)
    warmup_s = clock() - t_warm
    active_actions, active_latents, active_origin = first["actions"], first["future_latents"], 0
    horizon = active_actions.shape[1]
    if logger is not None:
        logger.log_chunk(robot.clock_ns(), active_actions[0], active_latents[0])

    has_extras = hasattr(robot, "step_extras")
    executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="chunk-inference")
    pending: tuple[concurrent.futures.Future, int] | None = None
    last_request_tick = 0
    t0 = clock()
    scheduled = t0
    ticks = 0
    try:
        end_of_session = t0 + config.n_ticks * period - 1e-9
        for k in range(config.n_ticks):
            if config.realtime and scheduled >= end_of_session:
                break  # the session's time is up: missed ticks were dropped, not appended
            if config.realtime:
                wait = scheduled - clock()
                if wait > 0:
                    sleep(wait)
            start = clock()
            obs = robot.read_observation()
            if logger is not None:
                obs_time_ns = robot.clock_ns()
                extras = robot.step_extras() if has_extras else None
            t_read = clock()
            schema.check_obs(obs, spec or robot.obs_spec, where="robot observation")
            obs_b = _batched(obs)

            # Offline, the swap waits for the chunk (tick k + 1 for a chunk requested at tick k): wall-clock thread
            # timing must not decide which chunk a tick uses, or two identical runs would send different targets.
            if pending is not None and (pending[0].done() or not config.realtime):
                out, staged, latency = pending[0].result()  # re-raises an inference error here, in the loop thread
                chunk_latencies.append(latency)
                active_actions, active_latents, active_origin = out["actions"], out["future_latents"], pending[1]
                active_staged = staged
                swap_ages.append(k - active_origin)
                if logger is not None:
                    logger.log_chunk(robot.clock_ns(), active_actions[0], active_latents[0])
                pending = None
            if pending is None and k - last_request_tick >= every:
                pending = (executor.submit(infer_chunk, obs_b, next_key()), k)
                last_request_tick = k

            step_idx = k - active_origin
            if step_idx >= horizon:
                starved += 1
                step_idx = horizon - 1
            if not all(np.isfinite(obs[field]).all() for field in ("tactile", "proprio")):
                nonfinite_obs += 1
            chunk_in_flight = pending is not None and not pending[0].done()
            t_ctrl = clock()
            action = control(active_staged, active_actions, active_latents, obs_b["tactile"], step_idx)[0]
            t_ctrl_end = clock()
            if not np.isfinite(action).all():
                # Never command a NaN: hold the last finite command (the chunk's own action before any has been sent).
                held_nonfinite += 1
                fallback = last_sent if last_sent is not None else active_actions[0, step_idx]
                if not np.isfinite(fallback).all():
                    raise FloatingPointError(
                        f"tick {k}: the controller and the chunk both produced non-finite actions "
                        "and no finite command was sent before; stopping"
                    )
                action = fallback
            robot.send_joint_targets(action)
            last_sent = action
            t_sent = clock()
            if logger is not None:
                logger.log_step(obs_time_ns, obs, action, extras)
            end = clock()
            monitor.record(
                scheduled,
                start,
                end,
                t_ctrl_end - t_ctrl,
                t_read - start,
                t_sent - t_ctrl_end,
                end - t_sent,
                chunk_in_flight,
            )
            ticks += 1
            scheduled = monitor.next_schedule(scheduled, end) if config.realtime else end
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
    latency = _finished_latency(pending[0] if pending is not None else None)
    if latency is not None:
        chunk_latencies.append(latency)
    wall = clock() - t0
    notes = []
    if nonfinite_obs or held_nonfinite:
        notes.append(
            f"{nonfinite_obs} observation(s) held NaN/inf; {held_nonfinite} non-finite action(s) were replaced "
            f"by the last finite command"
        )
    if starved:
        notes.append(
            f"{starved} tick(s) held the last action of a chunk: action_horizon {horizon} < "
            f"{every} ticks per chunk + inference latency; export with a longer horizon "
            f"(>= {every + 1 + int(np.ceil(max(chunk_latencies or [0]) / period))}) or fewer execute_steps"
        )
    busy, idle = _stats_ms(monitor.control_chunk_in_flight), _stats_ms(monitor.control_chunk_idle)
    devices = getattr(policy, "devices", None) or {}
    if busy["n"] and idle["n"] and busy["p99"] > max(2 * idle["p99"], idle["p99"] + 1.0):
        shared = devices.get("chunk") == devices.get("controller") and devices.get("chunk") is not None
        notes.append(
            f"controller steps issued while a chunk was computing took p99 {busy['p99']:.2f} ms, against "
            f"{idle['p99']:.2f} ms otherwise"
            + (
                f": both run on {devices['chunk']}, so the step queues behind the chunk's kernels; load the "
                f"artefact with controller_platform='cpu' to keep the 30 Hz step off that device"
                if shared
                else ""
            )
        )
    return LoopReport(
        ticks=ticks,
        wall_s=wall,
        control_hz=config.control_hz,
        chunk_hz=config.control_hz / every,
        steps_per_chunk=every,
        overruns=monitor.overruns,
        missed_ticks=monitor.missed_ticks,
        worst_lateness_ms=monitor.worst_lateness_s * 1e3,
        start_jitter_ms=_stats_ms(monitor.start_jitter),
        tick_work_ms=_stats_ms(monitor.work),
        controller_ms=_stats_ms(monitor.control_chunk_in_flight + monitor.control_chunk_idle),
        controller_ms_chunk_in_flight=busy,
        controller_ms_chunk_idle=idle,
        robot_read_ms=_stats_ms(monitor.robot_read),
        robot_send_ms=_stats_ms(monitor.robot_send),
        logging_ms=_stats_ms(monitor.logging),
        chunks=1 + len(chunk_latencies),
        chunk_latency_ms=_stats_ms(chunk_latencies),
        chunk_overruns=sum(lat > chunk_period for lat in chunk_latencies),
        starved_ticks=starved,
        nonfinite_observations=nonfinite_obs,
        held_nonfinite_actions=held_nonfinite,
        chunk_age_at_swap_ticks={
            "mean": float(np.mean(swap_ages)) if swap_ages else float("nan"),
            "max": int(max(swap_ages)) if swap_ages else 0,
        },
        notes=notes,
        warmup_s=warmup_s,
    )

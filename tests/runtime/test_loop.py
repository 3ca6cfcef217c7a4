"""The 30 Hz loop: timing report, chunk scheduling (2 Hz, overlapped, origin-aligned), overruns, starvation."""

import os
import threading
import time

import jax
import numpy as np
import pytest

from unitac_jax.runtime import LoopConfig, run_control_loop
from unitac_jax.runtime.client import RemotePolicy
from unitac_jax.runtime.server import PolicyServer
from unitac_jax.schema import SchemaError


class LaggedJointTestRobot:
    """TEST DOUBLE, not a simulator: joints follow the targets with a first-order lag; the images and tactile
    fields are synthetic patterns of the joint state. Its read counter travels in proprio[15] (a slot a real
    arm fills with the gripper velocity) so the tests can tell which tick an observation came from."""

    def __init__(self, obs_spec, slow_send_at=None, slow_send_s=0.0):
        self.obs_spec = obs_spec
        self.q = np.zeros(8, np.float32)
        self.reads = 0
        self.sent = []
        self.slow_send_at = slow_send_at
        self.slow_send_s = slow_send_s
        self._rs = np.random.default_rng(0)

    def read_observation(self):
        shapes = self.obs_spec.shapes()
        proprio = np.concatenate([self.q, np.zeros(8, np.float32)])
        proprio[15] = self.reads
        self.reads += 1
        level = np.uint8(int(abs(self.q[0]) * 100) % 256)
        return {
            "images": np.full(shapes["images"][0], level, np.uint8),
            "tactile": np.full(shapes["tactile"][0], float(self.q[7]), np.float32),
            "proprio": proprio.astype(np.float32),
        }

    def send_joint_targets(self, action):
        assert action.shape == (8,) and np.isfinite(action).all()
        if self.slow_send_at is not None and len(self.sent) == self.slow_send_at:
            time.sleep(self.slow_send_s)
        self.sent.append(np.array(action))
        self.q = self.q + 0.3 * (action - self.q)

    def clock_ns(self):
        return len(self.sent) * 33_333_333


class RecordingPolicy:
    """Wraps a runtime.Policy; records each chunk's origin tick and each controller call's step index."""

    def __init__(self, policy, chunk_delay_s=0.0):
        self.policy = policy
        self.obs_spec = policy.obs_spec
        self.execute_steps = getattr(policy, "execute_steps", None)
        self.chunk_delay_s = chunk_delay_s
        self.chunks = []  # (origin tick, actions array)
        self.calls = []  # (origin tick of the chunk used, step_idx)
        self._lock = threading.Lock()

    def chunk(self, obs, ids, rng):
        read = int(obs["proprio"][0, 15])
        if self.chunks and self.chunk_delay_s:
            time.sleep(self.chunk_delay_s)
        out = self.policy.chunk(obs, ids, rng)
        with self._lock:
            self.chunks.append((max(read - 1, 0), out["actions"]))  # read 0 is before tick 0; read k+1 is tick k
        return out

    def control(self, base_chunk, latents, tactile, step_idx):
        with self._lock:
            origin = next(o for o, a in self.chunks if a is base_chunk)
        self.calls.append((origin, int(step_idx[0])))
        return self.policy.control(base_chunk, latents, tactile, step_idx)


IDS = np.arange(1, 9, dtype=np.int32)


def test_loop_runs_n_seconds_with_overlapped_2hz_chunks(policy):
    robot = LaggedJointTestRobot(policy.obs_spec)
    rec = RecordingPolicy(policy)
    report = run_control_loop(rec, robot, IDS, LoopConfig(duration_s=2.0))
    assert report.ticks + report.missed_ticks == 60
    assert len(robot.sent) == report.ticks
    assert 1.9 <= report.wall_s <= 4.0
    assert report.controller_ms["n"] == report.ticks and report.controller_ms["p50"] > 0
    assert report.start_jitter_ms["p50"] < 15
    # Chunks were requested every 15 ticks, from the observation of that tick.
    origins = [o for o, _ in rec.chunks]
    assert origins[:4] == [0, 15, 30, 45]
    assert report.chunks == len(rec.chunks) and report.chunk_latency_ms["n"] >= 3
    # Every controller call indexed its chunk by ticks since that chunk's observation.
    loop_calls = rec.calls[1:]  # the first call is the warm-up before tick 0
    for tick, (origin, step_idx) in enumerate(loop_calls):
        assert step_idx == min(tick - origin, 14), (tick, origin, step_idx)
    # A fresh chunk replaced the old one as soon as it arrived (within a few ticks of its request). With
    # H = 15 = one 2 Hz cycle, the old chunk runs out the tick its successor is requested, so the loop holds
    # its last action until the swap: those ticks, and only those, are reported as starved.
    assert report.chunk_age_at_swap_ticks["max"] <= 5
    held = sum(tick - origin > 14 for tick, (origin, _) in enumerate(loop_calls))
    assert report.starved_ticks == held
    assert held <= 3 * report.chunk_age_at_swap_ticks["max"] + 3
    assert {o for o, _ in loop_calls} >= {0, 15, 30}


def test_deadline_monitor_counts_overruns_and_drops_missed_ticks(policy):
    robot = LaggedJointTestRobot(policy.obs_spec, slow_send_at=10, slow_send_s=0.2)  # 6 periods stalled
    report = run_control_loop(policy, robot, IDS, LoopConfig(duration_s=1.5))
    assert report.overruns >= 1 and report.worst_lateness_ms >= 150
    assert report.missed_ticks >= 4
    assert report.ticks + report.missed_ticks == 45
    # No burst of catch-up commands after the stall: the next tick starts less than two periods late.
    assert report.start_jitter_ms["max"] < 2 * 1000 / 30


def test_slow_chunk_inference_starves_holds_last_action_and_is_reported(policy):
    robot = LaggedJointTestRobot(policy.obs_spec)
    rec = RecordingPolicy(policy, chunk_delay_s=0.7)  # > 500 ms: slower than the 2 Hz cycle
    report = run_control_loop(rec, robot, IDS, LoopConfig(duration_s=2.0))
    assert report.chunk_overruns >= 1 and report.starved_ticks > 0
    assert max(s for _, s in rec.calls) == 14  # held at the chunk's last action, never past it
    assert report.chunk_age_at_swap_ticks["max"] >= 20


def test_a_policy_that_stages_chunks_gets_every_tick_its_staged_chunk_and_step(policy):
    """With a runtime.Policy the loop stages each chunk once on the controller's device (in the chunk thread)
    and passes the staged arrays and step index every tick; the actions sent are the numpy path's."""

    class StagingRecorder(RecordingPolicy):
        def __init__(self, policy):
            super().__init__(policy)
            self.staged = []  # (numpy actions, StagedChunk)

        def stage_for_control(self, actions, latents):
            s = self.policy.stage_for_control(actions, latents)
            with self._lock:
                self.staged.append((actions, s))
            return s

        def control(self, base_chunk, latents, tactile, step_idx):
            with self._lock:
                actions, s = next((a, s) for a, s in self.staged if s.actions is base_chunk)
                origin = next(o for o, a in self.chunks if a is actions)
            assert latents is s.future_latents and isinstance(step_idx, jax.Array)
            step = int(step_idx[0])
            assert step_idx is s.step_indices[step]
            self.calls.append((origin, step))
            got = self.policy.control(base_chunk, latents, tactile, step_idx)
            want = self.policy.control(actions, np.asarray(latents), tactile, np.array([step], np.int32))
            np.testing.assert_array_equal(got, want)
            return got

    robot = LaggedJointTestRobot(policy.obs_spec)
    rec = StagingRecorder(policy)
    report = run_control_loop(rec, robot, IDS, LoopConfig(duration_s=1.0))
    assert len(rec.staged) == len(rec.chunks) >= 2  # every chunk staged once
    assert len(rec.calls) == report.ticks + 1  # + the warm-up call
    for tick, (origin, step) in enumerate(rec.calls[1:]):
        assert step == min(tick - origin, 14)


class SharedDevicePolicy(RecordingPolicy):
    """TEST DOUBLE of one GPU's single compute stream: a controller step issued while a chunk computes waits
    `queue_s` (as it would behind the chunk's kernels); both functions report the same device."""

    devices = {"chunk": "cuda:0", "controller": "cuda:0"}

    # 20 ms of queueing: the note needs busy p99 > 2 x idle p99, and on a loaded 2-core CI box (another
    # xdist worker compiling) the idle p99 reached 4+ ms, which an 8 ms queue did not clear.
    # compute=False: after the first chunk, later ones return its output without computing. On a 2-core box
    # a real chunk computing on the CPU slows the controller beside it (a genuine slowdown the note reports),
    # so a run meant to have nothing to report must not compute one.
    def __init__(self, policy, chunk_s=0.2, queue_s=0.020, compute=True):
        super().__init__(policy)
        self.chunk_s, self.queue_s, self.compute = chunk_s, queue_s, compute
        self.computing = threading.Event()
        self._first = None

    def chunk(self, obs, ids, rng):
        self.computing.set()
        try:
            time.sleep(self.chunk_s)
            if self.compute or self._first is None:
                self._first = super().chunk(obs, ids, rng)
            return self._first
        finally:
            self.computing.clear()

    def control(self, base_chunk, latents, tactile, step_idx):
        if self.computing.is_set():
            time.sleep(self.queue_s)
        return super().control(base_chunk, latents, tactile, step_idx)


def test_controller_time_is_split_by_chunk_in_flight_and_queueing_is_reported(policy):
    robot = LaggedJointTestRobot(policy.obs_spec)
    rec = SharedDevicePolicy(policy)
    report = run_control_loop(rec, robot, IDS, LoopConfig(duration_s=2.0))
    busy, idle = report.controller_ms_chunk_in_flight, report.controller_ms_chunk_idle
    assert busy["n"] + idle["n"] == report.controller_ms["n"] == report.ticks
    assert busy["n"] >= 6 and idle["n"] >= 6  # a 200 ms chunk every 500 ms covers ~6 of every 15 ticks
    assert busy["p50"] >= 20.0 > idle["p50"]
    note = next(n for n in report.notes if "while a chunk was computing" in n)
    assert "cuda:0" in note and "controller_platform='cpu'" in note
    # Without the queueing there is nothing to report.
    calm = run_control_loop(
        SharedDevicePolicy(policy, queue_s=0.0, compute=False),
        LaggedJointTestRobot(policy.obs_spec),
        IDS,
        LoopConfig(duration_s=2.0),
    )
    assert not any("while a chunk was computing" in n for n in calm.notes)


def test_loop_drives_the_robot_through_the_policy_server(policy):
    with PolicyServer(policy, transport="tcp") as srv:
        remote = RemotePolicy(srv.url)
        try:
            robot = LaggedJointTestRobot(remote.obs_spec)
            report = run_control_loop(remote, robot, IDS, LoopConfig(duration_s=1.0))
        finally:
            remote.close()
    assert report.ticks + report.missed_ticks == 30 and report.chunks >= 2
    assert np.isfinite(np.stack(robot.sent)).all()


def test_non_finite_actions_are_never_sent(policy):
    class NaNEveryFifthTick(RecordingPolicy):
        def control(self, *args):
            out = super().control(*args)
            return out * np.nan if len(self.calls) % 5 == 0 else out

    robot = LaggedJointTestRobot(policy.obs_spec)
    report = run_control_loop(NaNEveryFifthTick(policy), robot, IDS, LoopConfig(duration_s=0.5))
    assert np.isfinite(np.stack(robot.sent)).all()
    assert report.held_nonfinite_actions == sum(1 for i in range(2, report.ticks + 2) if i % 5 == 0)
    assert any("non-finite" in n for n in report.notes)


def test_bad_robot_observation_stops_the_loop_with_a_schema_error(policy):
    class WrongCamera(LaggedJointTestRobot):
        def read_observation(self):
            obs = super().read_observation()
            if self.reads > 3:
                obs["images"] = obs["images"][:1]
            return obs

    with pytest.raises(SchemaError, match="robot observation: field 'images' has shape"):
        run_control_loop(policy, WrongCamera(policy.obs_spec), IDS, LoopConfig(duration_s=1.0))


class LabelledTestRobot(LaggedJointTestRobot):
    """TEST DOUBLE with step_extras(): synthetic but schema-valid contact labels / wrenches, as a sim provides."""

    def step_extras(self):
        from unitac_jax.data.episode import Labels

        k = self.reads
        return {
            "labels": Labels(
                stage=np.int8(k % 3),
                intensity=np.float32(0.1),
                intensity_level=np.int8(1),
                slip_risk=np.int8(0),
                slip_score=np.float32(0.0),
                visible=np.array([True, False]),
                dominant=np.int8(2),
            ),
            "pad_wrench": np.full((2, 3), 0.5, np.float32),
            "perturbation": np.zeros((2, 6), np.float32),
            "perturbed": np.bool_(False),
            "recovery": np.bool_(False),
        }


def test_session_mcap_reads_back_through_the_dataset_reader(policy, tmp_path):
    from unitac_jax.data import mcap
    from unitac_jax.runtime.mcap_log import SessionLogger

    robot = LabelledTestRobot(policy.obs_spec)
    logger = SessionLogger(
        str(tmp_path),
        policy.obs_spec,
        task="insert_usb",
        instruction="insert the usb",
        segment_steps=20,
        robot=robot,
        extra_meta={"model_name": policy.model_name},
    )
    report = run_control_loop(policy, robot, IDS, LoopConfig(duration_s=1.0), logger=logger)
    logger.close()
    assert [os.path.basename(p) for p in logger.paths] == ["episode_000000.mcap", "episode_000001.mcap"]
    episodes = [mcap.read_episode(p) for p in logger.paths]
    actions = np.concatenate([ep.action for ep, _ in episodes])
    times = np.concatenate([ep.time_ns for ep, _ in episodes])
    assert actions.shape == (report.ticks, 8)
    np.testing.assert_array_equal(actions, np.stack(robot.sent))  # bit-exact: what was sent is what was logged
    assert (np.diff(times) > 0).all()
    ep0, meta0 = episodes[0]
    assert meta0.task == "insert_usb" and meta0.extra["source"] == "runtime" and meta0.extra["segment"] == "0"
    assert ep0.images.shape == (20, 2, *policy.obs_spec.image_hw, 3)
    # Observation i of the log is the one read at tick i (the read counter rides in proprio[15]).
    np.testing.assert_array_equal(ep0.proprio[:, 15], np.arange(1, 21))
    chunks = np.load(tmp_path / "chunks_000000.npz")
    assert chunks["actions"].shape[1:] == (15, 8) and chunks["time_ns"][0] <= times[0]


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("UNITAC_RUN_SIM_TESTS") != "1",
    reason="compiling the MJX scene costs ~40 s of CPU (~2 min on a busy 2-core machine): opt in with "
    "UNITAC_RUN_SIM_TESTS=1",
)
def test_sim_robot_session_logs_a_complete_episode(tmp_path):
    from unitac_jax.data import mcap
    from unitac_jax.export import export_policy
    from unitac_jax.export.selftest_policy import make_selftest_policy_functions
    from unitac_jax.runtime import load_artifact
    from unitac_jax.runtime.mcap_log import SessionLogger
    from unitac_jax.runtime.sim_robot import SimRobot

    robot = SimRobot("insert_usb", seed=1)
    # Untrained weights around the home pose, as a trained policy would command (random joint targets far
    # from home drive the scene into states a policy would never reach).
    pf = make_selftest_policy_functions(
        obs_spec=robot.obs_spec,
        instruction_len=8,
        width=8,
        action_mean=robot.env.home_ctrl,
        action_std=[0.02] * 7 + [0.002],
    )
    export_policy(pf, str(tmp_path / "art"))
    policy = load_artifact(str(tmp_path / "art"), expected_obs_spec=robot.obs_spec)
    policy.warmup()
    logger = SessionLogger(
        str(tmp_path / "log"),
        robot.obs_spec,
        task="insert_usb",
        instruction="insert the usb",
        robot=robot,
        extra_meta={"source_robot": "sim"},
    )
    report = run_control_loop(policy, robot, IDS, LoopConfig(duration_s=1.0, realtime=False), logger=logger)
    logger.close()
    assert report.ticks == 30 and robot.steps == 30 and report.nonfinite_observations == 0
    ep, meta = mcap.read_episode(logger.paths[0])
    assert ep.action.shape == (30, 8) and ep.labels is not None and ep.pad_wrench.shape == (30, 2, 3)
    from unitac_jax.data.episode import control_times_ns

    np.testing.assert_array_equal(ep.time_ns, control_times_ns(30))  # stamped with sim time of each observation
    assert meta.task == "insert_usb"


def test_a_chunk_cancelled_by_the_loops_shutdown_is_not_counted_and_does_not_raise():
    # The race behind a CI failure: a chunk requested on one of the last ticks still waits in the executor's
    # queue when the loop shuts the executor down, which cancels it; asking a cancelled future for its
    # exception raises CancelledError, so the loop's end-of-session accounting failed with it.
    import concurrent.futures

    from unitac_jax.runtime.loop import _finished_latency

    release = threading.Event()
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
    running = pool.submit(release.wait)
    queued = pool.submit(lambda: ({}, 0.1))
    pool.shutdown(wait=False, cancel_futures=True)
    release.set()
    running.result()
    assert queued.cancelled()
    assert _finished_latency(queued) is None
    done = concurrent.futures.Future()
    done.set_result(({}, None, 0.25))
    assert _finished_latency(done) == 0.25
    failed = concurrent.futures.Future()
    failed.set_exception(RuntimeError("inference failed"))
    assert _finished_latency(failed) is None and _finished_latency(None) is None
    pending = concurrent.futures.Future()
    assert _finished_latency(pending) is None


class JitteryChunkPolicy:
    """Wraps a runtime.Policy; each chunk takes a different, unpredictable extra time, as a loaded machine's would."""

    def __init__(self, policy, seed):
        self.policy = policy
        self.obs_spec = policy.obs_spec
        self._rs = np.random.default_rng(seed)

    def chunk(self, obs, ids, rng):
        time.sleep(float(self._rs.uniform(0.0, 0.03)))
        return self.policy.chunk(obs, ids, rng)

    def control(self, base_chunk, latents, tactile, step_idx):
        return self.policy.control(base_chunk, latents, tactile, step_idx)


def test_offline_runs_are_deterministic_whatever_the_chunk_timing(policy):
    # realtime=False: a chunk requested at tick k is swapped in at tick k + 1, however long it took, so two
    # identical sessions send identical targets (the swap used to be whichever tick found the chunk done).
    runs = []
    for seed in (0, 1):
        robot = LaggedJointTestRobot(policy.obs_spec)
        report = run_control_loop(
            JitteryChunkPolicy(policy, seed), robot, IDS, LoopConfig(duration_s=2.0, realtime=False)
        )
        assert report.ticks == 60 and report.chunk_age_at_swap_ticks["max"] == 1
        runs.append(np.stack(robot.sent))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_the_loop_replans_at_the_artefacts_execute_steps(selftest_pf, tmp_path):
    from unitac_jax.export import export_policy
    from unitac_jax.export.exporter import ExportError
    from unitac_jax.runtime import load_artifact

    manifest = export_policy(selftest_pf, str(tmp_path / "art"), platforms=("cpu",), execute_steps=5)
    assert manifest["rates"] == {"chunk_hz": 6, "control_hz": 30, "steps_per_chunk": 5}
    policy = load_artifact(str(tmp_path / "art"))
    assert policy.execute_steps == 5
    rec = RecordingPolicy(policy)
    report = run_control_loop(rec, LaggedJointTestRobot(policy.obs_spec), IDS, LoopConfig(1.0, realtime=False))
    # a chunk from every 5th tick's observation, swapped in at the next tick (offline), indexed from its origin
    assert [o for o, _ in rec.chunks] == list(range(0, 30, 5))
    assert report.steps_per_chunk == 5 and report.chunk_hz == 6 and report.chunks == 6
    assert max(step for _, step in rec.calls) == 5 and report.starved_ticks == 0
    # an explicit LoopConfig.execute_steps overrides the artefact's
    rec = RecordingPolicy(policy)
    report = run_control_loop(
        rec, LaggedJointTestRobot(policy.obs_spec), IDS, LoopConfig(1.0, realtime=False, execute_steps=10)
    )
    assert [o for o, _ in rec.chunks] == [0, 10, 20] and report.steps_per_chunk == 10
    with pytest.raises(ExportError, match="execute_steps=16.*action horizon 15"):
        export_policy(selftest_pf, str(tmp_path / "bad"), platforms=("cpu",), execute_steps=16)

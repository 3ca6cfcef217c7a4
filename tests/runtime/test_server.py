"""Policy server: round trip, health, timing, errors answered (not crashes) on malformed requests, and its limits."""

import socket
import struct
import time

import numpy as np
import pytest

from unitac_jax.runtime import wire
from unitac_jax.runtime.client import PolicyClient, PolicyServerError
from unitac_jax.runtime.server import PolicyServer, ServerLimits, websockets_available

TRANSPORTS = [
    "tcp",
    pytest.param("websocket", marks=pytest.mark.skipif(not websockets_available(), reason="websockets not installed")),
]


@pytest.fixture(scope="module", params=TRANSPORTS)
def served(request, policy):
    with PolicyServer(policy, transport=request.param) as srv:
        yield srv


def test_round_trip_matches_local_policy_and_reports_timing(served, policy):
    ex = policy.example_inputs(1, seed=5)
    with PolicyClient(served.url) as c:
        remote = c.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
        timing = c.last_timing
        local = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
        for k in ("actions", "future_latents"):
            np.testing.assert_array_equal(remote[k], local[k])
            assert remote[k].dtype == np.float32
        assert 0 < timing["compute_ms"] <= timing["server_ms"] <= timing["round_trip_ms"]
        act = c.control(remote["actions"], remote["future_latents"], ex["obs"]["tactile"], np.array([4], np.int32))
        np.testing.assert_array_equal(
            act,
            policy.control(local["actions"], local["future_latents"], ex["obs"]["tactile"], np.array([4], np.int32)),
        )
        meta = c.metadata()
        assert meta["schema"]["tactile_hw"] == list(policy.obs_spec.tactile_hw)
        assert meta["rates"]["control_hz"] == 30


def test_malformed_requests_get_errors_and_the_server_keeps_serving(served, policy):
    ex = policy.example_inputs(1)
    with PolicyClient(served.url) as c:
        before = c.health()
        reply = c.send_raw(b"\x93not msgpack at all")
        assert reply["ok"] is False and reply["error"]["type"] == "BadRequest"
        reply = c.send_raw(wire.pack({"id": 7, "method": "explode", "args": {}}))
        assert reply["id"] == 7 and "unknown method 'explode'" in reply["error"]["message"]
        with pytest.raises(PolicyServerError, match=r"missing args \['rng'\]"):
            c.call("chunk", obs=ex["obs"], instruction_ids=ex["instruction_ids"])
        with pytest.raises(PolicyServerError, match=r"SchemaError: chunk observation: field 'images' has shape"):
            c.chunk(dict(ex["obs"], images=ex["obs"]["images"][:, :1]), ex["instruction_ids"], ex["rng"])
        bad_array = {"__ndarray__": True, "dtype": "<f4", "shape": [1, 16], "data": b"\0" * 5}
        reply = c.send_raw(wire.pack({"id": 8, "method": "control", "args": {"base_chunk": bad_array}}))
        assert reply["error"]["type"] == "BadRequest" and "array data has 5 bytes" in reply["error"]["message"]
        after = c.health()
        assert after["status"] == "ok"
        assert after["errors"] - before["errors"] == 5
        assert after["requests"] - before["requests"] == 6  # five bad ones and the first health check
        # Still computing correctly after the bad requests.
        out = c.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
        assert np.isfinite(out["actions"]).all()


def test_tcp_oversized_frame_is_answered_then_dropped(policy):
    with PolicyServer(policy, transport="tcp") as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
            s.sendall(struct.pack(">I", wire.MAX_FRAME_BYTES + 1))
            reply = wire.unpack(wire.recv_frame(s))
            assert reply["ok"] is False and "over the" in reply["error"]["message"]
            assert wire.recv_frame(s) is None  # the server closed this connection ...
        with PolicyClient(srv.url) as c:  # ... and serves the next one
            assert c.health()["status"] == "ok"


def test_wire_refuses_object_arrays():
    with pytest.raises(wire.WireError, match="dtype object"):
        wire.pack({"x": np.array([object()], dtype=object)})
    back = wire.unpack(wire.pack({"a": np.arange(6, dtype=np.int16).reshape(2, 3), "s": np.float32(2.5)}))
    assert back["a"].dtype == np.int16 and back["a"].tolist() == [[0, 1, 2], [3, 4, 5]] and back["s"] == 2.5


def _raw_reply(sock):
    frame = wire.recv_frame(sock)
    return None if frame is None else wire.unpack(frame)


@pytest.fixture(scope="module", params=TRANSPORTS)
def guarded(request, policy):
    """A server with a shared token, on each transport."""
    with PolicyServer(policy, transport=request.param, limits=ServerLimits(token="s3cret")) as srv:
        yield srv


def test_a_server_with_a_token_refuses_requests_without_it(guarded, policy):
    with PolicyClient(guarded.url) as c, pytest.raises(PolicyServerError, match="Unauthorized: the request's 'token'"):
        c.health()
    with PolicyClient(guarded.url, token="s3cre") as c, pytest.raises(PolicyServerError, match="Unauthorized"):
        c.metadata()
    ex = policy.example_inputs(1, seed=2)
    with PolicyClient(guarded.url, token="s3cret") as c:
        out = c.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
        local = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
        np.testing.assert_array_equal(out["actions"], local["actions"])


def test_non_finite_inputs_out_of_range_indices_and_unserved_batches_are_refused(served, policy):
    ex = policy.example_inputs(1, seed=3)
    out = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    nan_tactile = ex["obs"]["tactile"].copy()
    nan_tactile[0, 1, 2, 3, 0] = np.nan
    with PolicyClient(served.url) as c:
        with pytest.raises(PolicyServerError, match=r"BadRequest: chunk: field 'obs.tactile' holds 1 NaN/inf"):
            c.chunk(dict(ex["obs"], tactile=nan_tactile), ex["instruction_ids"], ex["rng"])
        with pytest.raises(PolicyServerError, match=r"control: field 'tactile' holds 1 NaN/inf"):
            c.control(out["actions"], out["future_latents"], nan_tactile, np.array([0], np.int32))
        with pytest.raises(
            PolicyServerError,
            match=r"SchemaError: control: field 'step_idx' holds 15..15, outside "
            r"\[0, 15\)",
        ):
            c.control(out["actions"], out["future_latents"], ex["obs"]["tactile"], np.array([15], np.int32))
        bad_ids = ex["instruction_ids"].copy()
        bad_ids[0, 0] = policy.instruction_vocab_size
        with pytest.raises(PolicyServerError, match=r"instruction_ids holds .* outside the model's vocabulary"):
            c.chunk(ex["obs"], bad_ids, ex["rng"])
        ex3 = policy.example_inputs(3, seed=3)
        with pytest.raises(PolicyServerError, match=r"batch 3 is not served; this server serves batch sizes \[1\]"):
            c.chunk(ex3["obs"], ex3["instruction_ids"], ex3["rng"])
        assert c.metadata()["batch_sizes"] == [1]
        assert c.health()["status"] == "ok"


def test_allowed_non_finite_inputs_and_batch_sizes_pass_through(policy):
    ex = policy.example_inputs(2, seed=4)
    ex["obs"]["proprio"][1, 0] = np.inf
    with PolicyServer(policy, transport="tcp", limits=ServerLimits(batch_sizes=(1, 2), allow_nonfinite=True)) as srv:
        with PolicyClient(srv.url) as c:
            out = c.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    assert out["actions"].shape == (2, policy.action_horizon, 8)


def test_batch_sizes_an_artefact_cannot_serve_are_refused_at_start(policy):
    class Batch1Only:
        has_symbolic_batch = False

    with pytest.raises(ValueError, match=r"batch sizes \[4\] need the symbolic-batch export"):
        PolicyServer(Batch1Only(), transport="tcp", limits=ServerLimits(batch_sizes=(1, 4)))


def test_idle_connections_are_closed_after_the_idle_timeout(policy):
    with PolicyServer(policy, transport="tcp", limits=ServerLimits(idle_timeout_s=0.5)) as srv:
        t0 = time.monotonic()
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as s:
            reply = _raw_reply(s)
            waited = time.monotonic() - t0
            assert reply["error"]["type"] == "IdleTimeout" and "idle_timeout_s=0.5" in reply["error"]["message"]
            assert wire.recv_frame(s) is None
        assert 0.4 <= waited < 5
        with PolicyClient(srv.url) as c:  # a busy client is not touched by the timeout
            for _ in range(3):
                time.sleep(0.2)
                assert c.health()["status"] == "ok"
            deadline = time.monotonic() + 5
            while c.health()["connections"] != 1 and time.monotonic() < deadline:
                time.sleep(0.05)  # the idle connection's thread has gone
            assert c.health()["connections"] == 1


@pytest.mark.skipif(not websockets_available(), reason="websockets not installed")
def test_idle_websocket_connections_are_closed_too(policy):
    from websockets.sync.client import connect

    with PolicyServer(policy, transport="websocket", limits=ServerLimits(idle_timeout_s=0.5)) as srv:
        with connect(srv.url) as ws:
            reply = wire.unpack(ws.recv(timeout=10))
            assert reply["error"]["type"] == "IdleTimeout"


def test_the_connection_cap_refuses_one_more_and_frees_its_slot_on_close(policy):
    with PolicyServer(policy, transport="tcp", limits=ServerLimits(max_connections=2)) as srv:
        a, b = PolicyClient(srv.url), PolicyClient(srv.url)
        assert a.health()["status"] == "ok" and b.health()["connections"] == 2
        with PolicyClient(srv.url) as c, pytest.raises(PolicyServerError, match=r"ServerBusy: .*max_connections=2"):
            c.health()
        b.close()
        deadline = time.monotonic() + 5
        while a.health()["connections"] != 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        with PolicyClient(srv.url) as c:
            assert c.health()["refused_connections"] == 1
        a.close()


def test_frames_over_the_size_or_in_flight_bound_are_refused_without_reading_them(policy):
    limits = ServerLimits(max_frame_bytes=4096, max_inflight_bytes=6000)
    with PolicyServer(policy, transport="tcp", limits=limits) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
            s.sendall(struct.pack(">I", 4097) + b"\0" * 4097)
            reply = _raw_reply(s)
            assert reply["error"]["type"] == "BadRequest" and "over the 4096-byte limit" in reply["error"]["message"]
            assert wire.recv_frame(s) is None
        # A slow sender holds 4000 bytes of the 6000-byte budget while its frame arrives; a second 4000-byte
        # frame meanwhile would go over it.
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as slow:
            slow.sendall(struct.pack(">I", 4000) + b"\0" * 10)
            deadline = time.monotonic() + 5
            while srv.budget.used != 4000 and time.monotonic() < deadline:
                time.sleep(0.01)
            with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as s:
                s.sendall(struct.pack(">I", 4000) + b"\0" * 4000)
                reply = _raw_reply(s)
                assert reply["error"]["type"] == "ServerBusy" and "max_inflight_bytes=6000" in reply["error"]["message"]
        deadline = time.monotonic() + 5
        while srv.budget.used and time.monotonic() < deadline:
            time.sleep(0.01)
        assert srv.budget.used == 0  # the slow frame's bytes were given back when its connection ended
        with PolicyClient(srv.url) as c:
            assert c.health()["status"] == "ok"


def test_bounded_load_many_clients_idle_clients_an_oversized_frame_and_the_cap(policy):
    from experiments.bench.bench_server_load import run_load

    report = run_load(policy, clients=10, requests=20, idle_clients=3, oversized=1, idle_timeout_s=1.0, deadline_s=120)
    assert report["lost_requests"] == 0 and report["requests_ok"] == 200, report["failures"]
    assert report["cap_refused"] and report["oversized_refused"] == 1 and report["idle_closed"] == 3
    assert 0.9 <= report["idle_closed_after_s"]["max"] < 10
    assert report["round_trip_ms"]["p99"] > 0
    assert report["threads"]["after"] <= report["threads"]["before"] + 3  # the connections' threads have gone

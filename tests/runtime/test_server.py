"""Policy server: round trip, health, timing, and errors answered (not crashes) on malformed requests."""

import socket
import struct

import numpy as np
import pytest

from unitac_jax.runtime import wire
from unitac_jax.runtime.client import PolicyClient, PolicyServerError
from unitac_jax.runtime.server import PolicyServer, websockets_available

TRANSPORTS = ["tcp", pytest.param("websocket", marks=pytest.mark.skipif(not websockets_available(),
                                                                         reason="websockets not installed"))]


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
        np.testing.assert_array_equal(act, policy.control(local["actions"], local["future_latents"],
                                                          ex["obs"]["tactile"], np.array([4], np.int32)))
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

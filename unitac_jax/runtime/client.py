"""Client of the policy server, and `RemotePolicy`, which lets the control loop drive an arm from it.

Only the stdlib, numpy and msgpack (plus websockets for ws:// addresses); no jax is needed on the robot side.
"""

from __future__ import annotations

import itertools
import socket
import time
from typing import Any, Mapping
from urllib.parse import urlparse

import numpy as np

from unitac_jax.runtime import wire
from unitac_jax.schema import ObsSpec


class PolicyServerError(RuntimeError):
    """The server answered with an error; ``type`` is the server-side exception name."""

    def __init__(self, type_: str, message: str, timing: dict | None = None):
        self.type = type_
        self.message = message
        self.timing = timing or {}
        super().__init__(f"policy server error {type_}: {message}")


class PolicyClient:
    """Synchronous client: ``tcp://host:port`` or ``ws://host:port``. One request in flight at a time.

    ``token``: the server's shared token, sent with every request (servers started with one refuse requests
    without it)."""

    def __init__(self, address: str, timeout_s: float = 10.0, token: str | None = None):
        url = urlparse(address)
        if url.scheme not in ("tcp", "ws") or not url.hostname or not url.port:
            raise ValueError(f"address must look like tcp://127.0.0.1:8765 or ws://127.0.0.1:8765, got {address!r}")
        self.address = address
        self.scheme = url.scheme
        self._ids = itertools.count()
        self.last_timing: dict[str, float] = {}
        self._token = token
        if self.scheme == "tcp":
            self._sock = socket.create_connection((url.hostname, url.port), timeout=timeout_s)
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._ws = None
        else:
            from websockets.sync.client import connect

            # Entered as a context manager: websockets >= 16 deprecates using the connection without one.
            self._ws = connect(
                address, max_size=wire.MAX_FRAME_BYTES, compression=None, open_timeout=timeout_s
            ).__enter__()
            self._sock = None
        self._timeout_s = timeout_s

    def send_raw(self, payload: bytes) -> dict:
        """Send one already-encoded payload and return the decoded response map (for tests and tools)."""
        if self._ws is not None:
            self._ws.send(payload)
            reply = self._ws.recv(timeout=self._timeout_s)
        else:
            wire.send_frame(self._sock, payload)
            reply = wire.recv_frame(self._sock)
            if reply is None:
                raise ConnectionError(f"{self.address} closed the connection")
        return wire.unpack(reply)

    def call(self, method: str, **args: Any) -> Any:
        request_id = next(self._ids)
        t0 = time.perf_counter()
        request = {"id": request_id, "method": method, "args": args}
        if self._token is not None:
            request["token"] = self._token
        response = self.send_raw(wire.pack(request))
        rtt_ms = (time.perf_counter() - t0) * 1e3
        timing = dict(response.get("timing", {}))
        timing["round_trip_ms"] = rtt_ms
        self.last_timing = timing
        # An error without an id is the connection's, not a request's (ServerBusy, IdleTimeout, a bad frame).
        if not response.get("ok") and response.get("id") in (request_id, None):
            err = response.get("error", {})
            raise PolicyServerError(err.get("type", "?"), err.get("message", ""), timing)
        if response.get("id") != request_id:
            raise PolicyServerError("ProtocolError", f"response id {response.get('id')!r} != request id {request_id}")
        return wire.unpack(response["result"])

    def health(self) -> dict:
        return self.call("health")

    def metadata(self) -> dict:
        return self.call("metadata")

    def chunk(self, obs: Mapping[str, np.ndarray], instruction_ids: np.ndarray, rng: np.ndarray) -> dict:
        return self.call("chunk", obs=dict(obs), instruction_ids=instruction_ids, rng=rng)

    def control(self, base_chunk, future_latents, tactile, step_idx) -> np.ndarray:
        return self.call(
            "control", base_chunk=base_chunk, future_latents=future_latents, tactile=tactile, step_idx=step_idx
        )["action"]

    def close(self) -> None:
        if self._ws is not None:
            self._ws.__exit__(None, None, None)
        if self._sock is not None:
            self._sock.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RemotePolicy:
    """The runtime.Policy interface (chunk/control/obs_spec) backed by a server, for `run_control_loop`.

    Uses two connections so the 2 Hz chunk request (in the loop's worker thread) never waits behind, or
    delays, the 30 Hz controller requests.
    """

    def __init__(self, address: str, timeout_s: float = 10.0, token: str | None = None):
        self._chunk_client = PolicyClient(address, timeout_s, token)
        self._control_client = PolicyClient(address, timeout_s, token)
        meta = self._chunk_client.metadata()
        s = meta["schema"]
        self.obs_spec = ObsSpec(image_hw=tuple(s["image_hw"]), tactile_hw=tuple(s["tactile_hw"]))
        self.action_horizon = int(s["action_horizon"])
        self.instruction_len = int(s["instruction_len"])
        self.model_name = meta["model_name"]
        rates = meta.get("rates") or {}
        # the served artefact's replanning cadence, which run_control_loop follows (None: its default)
        self.execute_steps = rates.get("steps_per_chunk")

    def chunk(self, obs, instruction_ids, rng) -> dict:
        return self._chunk_client.chunk(obs, instruction_ids, rng)

    def control(self, base_chunk, future_latents, tactile, step_idx) -> np.ndarray:
        return self._control_client.control(base_chunk, future_latents, tactile, step_idx)

    def close(self) -> None:
        self._chunk_client.close()
        self._control_client.close()

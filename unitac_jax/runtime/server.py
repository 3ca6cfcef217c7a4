"""Policy server: serves a loaded artefact to a robot computer over a socket.

Request  {"id": any, "method": "health" | "metadata" | "chunk" | "control", "args": {...}, "token": str (optional)}
Response {"id": same, "ok": true, "result": <bin: msgpack of the result>, "timing": {...}}
      or {"id": same, "ok": false, "error": {"type": "...", "message": "..."}, "timing": {...}}
The result travels as a nested msgpack payload so the server can encode it (and time and validate
that) before it commits to a reply. Every request gets a response; a malformed request, a schema violation or
an exception inside the policy becomes an error response and the server carries on. ``timing`` holds
decode_ms, compute_ms, encode_ms (encode of the result, measured before the final pack) and server_ms (receipt
to reply). Transports and framing: `unitac_jax.runtime.wire`; the websocket transport needs the ``websockets``
package, the TCP one only the stdlib.

What the server refuses, each with an error reply naming the limit (`ServerLimits`, docs/RUNTIME.md):
  - observations or chunk inputs holding NaN/inf (``allow_nonfinite`` lets them through);
  - instruction ids outside the vocabulary and step indices outside the chunk (the artefact's checks);
  - batch sizes other than ``batch_sizes``: each new size would compile and cache another program;
  - a request without the shared ``token``, when one is set (constant-time comparison; off by default);
  - a connection beyond ``max_connections`` (told "ServerBusy", then closed);
  - a frame over ``max_frame_bytes``, or one that would take the bytes of frames being received or processed
    past ``max_inflight_bytes`` (told, then the connection is closed: its payload is never read);
and it closes a connection that has sent nothing for ``idle_timeout_s``.

CLI: python -m unitac_jax.runtime.server --artifact DIR [--host 127.0.0.1] [--port 8765] [--transport websocket|tcp]
     [--token-file PATH] [--batch-sizes 1] [--max-connections N] [--idle-timeout-s S] [--max-frame-mb M]
"""

from __future__ import annotations

import argparse
import dataclasses
import hmac
import os
import socket
import socketserver
import sys
import threading
import time
from typing import Any, Callable

import numpy as np

from unitac_jax.runtime import wire

_METHOD_ARGS = {
    "health": (),
    "metadata": (),
    "chunk": ("obs", "instruction_ids", "rng"),
    "control": ("base_chunk", "future_latents", "tactile", "step_idx"),
}


class BadRequest(ValueError):
    """The request is not one the server understands (decoding, method or arguments)."""


class Unauthorized(PermissionError):
    """The server has a shared token and the request's is missing or wrong."""


class ServerBusy(RuntimeError):
    """A server limit (connections, bytes in flight) refuses the connection or frame."""


@dataclasses.dataclass(frozen=True)
class ServerLimits:
    """Bounds on what one server accepts; every one is refused with an error reply naming it.

    A robot's `RemotePolicy` holds two connections and sends a frame at a time on each, so the defaults leave
    room for several clients and tools; a load test raises them (docs/RUNTIME.md)."""

    max_connections: int = 16
    idle_timeout_s: float = 60.0  # a connection silent this long is closed (a robot at 30 Hz is never near it)
    max_frame_bytes: int = 32 * 1024 * 1024  # one request: room for a chunk request of several batch items
    max_inflight_bytes: int = 256 * 1024 * 1024  # request frames being received or processed, all connections
    batch_sizes: tuple[int, ...] = (1,)
    allow_nonfinite: bool = False
    token: str | None = None

    def __post_init__(self):
        if self.max_connections < 1 or self.idle_timeout_s <= 0:
            raise ValueError(
                f"max_connections ({self.max_connections}) must be >= 1 and idle_timeout_s ({self.idle_timeout_s}) > 0"
            )
        if not 0 < self.max_frame_bytes <= min(self.max_inflight_bytes, wire.MAX_FRAME_BYTES):
            raise ValueError(
                f"max_frame_bytes ({self.max_frame_bytes}) must be > 0 and at most max_inflight_bytes "
                f"({self.max_inflight_bytes}) and the wire's {wire.MAX_FRAME_BYTES}"
            )
        if not self.batch_sizes or any(int(b) < 1 for b in self.batch_sizes):
            raise ValueError(f"batch_sizes must be positive integers, got {self.batch_sizes}")
        if self.token is not None and not self.token:
            raise ValueError("token is empty; pass None for no token")


class _ByteBudget:
    """A shared count of bytes in flight; `take` refuses rather than waits (a waiting reader holds its socket)."""

    def __init__(self, limit: int):
        self.limit = limit
        self.used = 0
        self._lock = threading.Lock()

    def take(self, n: int) -> None:
        with self._lock:
            if self.used + n > self.limit:
                raise ServerBusy(
                    f"a {n}-byte frame would take the bytes in flight to {self.used + n}, over the "
                    f"server's max_inflight_bytes={self.limit}; retry later or send smaller requests"
                )
            self.used += n

    def give(self, n: int) -> None:
        with self._lock:
            self.used -= n


def websockets_available() -> bool:
    try:
        import websockets.sync.server  # noqa: F401
    except ImportError:
        return False
    return True


def _error_frame(type_: str, message: str) -> bytes:
    return wire.pack({"id": None, "ok": False, "timing": {}, "error": {"type": type_, "message": message}})


class RequestHandler:
    """Transport-independent core: bytes in, bytes out, never raises for a bad request."""

    def __init__(self, policy: Any, limits: ServerLimits = ServerLimits()):
        self.policy = policy
        self.limits = limits
        symbolic = getattr(policy, "has_symbolic_batch", False)
        unservable = sorted(b for b in limits.batch_sizes if b != 1 and not symbolic)
        if unservable:
            raise ValueError(
                f"batch sizes {unservable} need the symbolic-batch export, which this artefact lacks; "
                f"serve batch_sizes=(1,)"
            )
        self._token = None if limits.token is None else limits.token.encode()
        self.started = time.time()
        self.requests = 0
        self.errors = 0
        self.connections = 0
        self.refused_connections = 0
        self._count_lock = threading.Lock()

    def metadata(self) -> dict:
        p = self.policy
        tok = getattr(p, "tokenizer", None)
        return {
            "model_name": p.model_name,
            "schema": p.schema,
            "rates": p.manifest["rates"],
            "platforms": p.manifest["jax_export"]["platforms"],
            "exported_by": p.manifest["exported_by"],
            "has_symbolic_batch": p.has_symbolic_batch,
            "batch_sizes": list(self.limits.batch_sizes),
            "tasks": sorted(tok.instructions) if tok is not None else [],
        }

    def health(self) -> dict:
        import jax

        return {
            "status": "ok",
            "model_name": self.policy.model_name,
            "uptime_s": time.time() - self.started,
            "requests": self.requests,
            "errors": self.errors,
            "connections": self.connections,
            "refused_connections": self.refused_connections,
            "backend": jax.default_backend(),
            "jax": jax.__version__,
        }

    def _check_token(self, request: dict) -> None:
        if self._token is None:
            return
        given = request.get("token")
        given = given.encode() if isinstance(given, str) else b""
        if not hmac.compare_digest(given, self._token):
            raise Unauthorized(
                "the request's 'token' is missing or wrong; the client must send the server's "
                "shared token (PolicyClient(..., token=...))"
            )

    def _check_inputs(self, method: str, args: dict) -> None:
        """Batch sizes the server serves, and finite floating-point inputs (unless allowed)."""
        if method == "chunk":
            first = np.shape(args["obs"].get("proprio", ()))
            arrays = {f"obs.{k}": v for k, v in args["obs"].items()}
        else:
            first = np.shape(args["base_chunk"])
            arrays = {k: args[k] for k in ("base_chunk", "future_latents", "tactile")}
        if first and first[0] not in self.limits.batch_sizes:
            raise BadRequest(
                f"{method}: batch {first[0]} is not served; this server serves batch sizes "
                f"{sorted(self.limits.batch_sizes)}"
            )
        if self.limits.allow_nonfinite:
            return
        for field, arr in arrays.items():
            arr = np.asarray(arr)
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                raise BadRequest(
                    f"{method}: field {field!r} holds {int(arr.size - np.isfinite(arr).sum())} "
                    f"NaN/inf value(s); the server refuses non-finite inputs (a NaN observation gives NaN "
                    f"actions); send finite values, or start the server with --allow-nonfinite"
                )

    def _dispatch(self, request: Any) -> Any:
        if not isinstance(request, dict):
            raise BadRequest(f"request must be a map, got {type(request).__name__}")
        self._check_token(request)
        method = request.get("method")
        if method not in _METHOD_ARGS:
            raise BadRequest(f"unknown method {method!r}; known: {sorted(_METHOD_ARGS)}")
        args = request.get("args", {})
        if not isinstance(args, dict):
            raise BadRequest(f"'args' must be a map, got {type(args).__name__}")
        missing = [a for a in _METHOD_ARGS[method] if a not in args]
        unknown = sorted(set(args) - set(_METHOD_ARGS[method]))
        if missing or unknown:
            raise BadRequest(
                f"{method}: missing args {missing}, unknown args {unknown}; expects {list(_METHOD_ARGS[method])}"
            )
        if method == "health":
            return self.health()
        if method == "metadata":
            return self.metadata()
        if method == "chunk" and not isinstance(args["obs"], dict):
            raise BadRequest("chunk: 'obs' must be a map of arrays")
        self._check_inputs(method, args)
        if method == "chunk":
            return self.policy.chunk(args["obs"], args["instruction_ids"], args["rng"])
        return {"action": self.policy.control(**{a: args[a] for a in _METHOD_ARGS["control"]})}

    def handle(self, payload: bytes) -> bytes:
        t_recv = time.perf_counter()
        request_id = None
        timing: dict[str, float] = {}
        try:
            try:
                request = wire.unpack(payload)
            except wire.WireError as e:
                raise BadRequest(str(e)) from None
            request_id = request.get("id") if isinstance(request, dict) else None
            t_decoded = time.perf_counter()
            timing["decode_ms"] = (t_decoded - t_recv) * 1e3
            result = self._dispatch(request)
            t_done = time.perf_counter()
            timing["compute_ms"] = (t_done - t_decoded) * 1e3
            body = wire.pack(result)  # pack once to time it and to fail here (not mid-reply) on bad output
            timing["encode_ms"] = (time.perf_counter() - t_done) * 1e3
            response = {"id": request_id, "ok": True, "result": body}
        except Exception as e:  # noqa: BLE001 — every failure becomes an answer, never a dead server
            with self._count_lock:
                self.errors += 1
            response = {"id": request_id, "ok": False, "error": {"type": type(e).__name__, "message": str(e)}}
        with self._count_lock:
            self.requests += 1
        timing["server_ms"] = (time.perf_counter() - t_recv) * 1e3
        response["timing"] = timing
        return wire.pack(response)

    def open_connection(self) -> bool:
        """Count a new connection in; False (and counted as refused) when the cap is reached."""
        with self._count_lock:
            if self.connections >= self.limits.max_connections:
                self.refused_connections += 1
                return False
            self.connections += 1
            return True

    def close_connection(self) -> None:
        with self._count_lock:
            self.connections -= 1

    def busy_message(self) -> str:
        return (
            f"the server has its max_connections={self.limits.max_connections} connections open; close one "
            f"or retry later"
        )


_LINGER_S = 1.0  # how long a refused connection is drained before it is closed


def _refuse(sock: socket.socket, type_: str, message: str) -> None:
    """Send one error frame and close so that the peer reads it: closing a socket with unread bytes in its
    receive buffer sends a reset, which can discard the reply at the peer, so what the peer still sends is read
    and dropped for up to _LINGER_S first."""
    try:
        sock.settimeout(_LINGER_S)
        wire.send_frame(sock, _error_frame(type_, message))
        sock.shutdown(socket.SHUT_WR)
        deadline = time.monotonic() + _LINGER_S
        while time.monotonic() < deadline and sock.recv(1 << 16):
            pass
    except OSError:
        pass


class _TCPHandler(socketserver.BaseRequestHandler):
    def handle(self):
        core: RequestHandler = self.server.core  # type: ignore[attr-defined]
        budget: _ByteBudget = self.server.budget  # type: ignore[attr-defined]
        sock: socket.socket = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if not core.open_connection():
            _refuse(sock, "ServerBusy", core.busy_message())
            return
        try:
            self._serve(core, budget, sock)
        finally:
            core.close_connection()

    @staticmethod
    def _serve(core: RequestHandler, budget: _ByteBudget, sock: socket.socket) -> None:
        limits = core.limits
        # Every recv waits at most idle_timeout_s: a silent connection (or one trickling a frame slower than
        # that per read) is closed, so it holds its thread and socket no longer.
        sock.settimeout(limits.idle_timeout_s)
        while True:
            taken = [0]

            def reserve(n: int) -> None:
                budget.take(n)
                taken[0] = n

            try:
                try:
                    payload = wire.recv_frame(sock, limits.max_frame_bytes, reserve)
                except (wire.WireError, ServerBusy) as e:  # the payload is not kept: answer once, then drop
                    _refuse(sock, "BadRequest" if isinstance(e, wire.WireError) else "ServerBusy", str(e))
                    return
                except TimeoutError:
                    _refuse(
                        sock,
                        "IdleTimeout",
                        f"no complete frame within idle_timeout_s={limits.idle_timeout_s:g}; the connection is closed",
                    )
                    return
                except OSError:
                    return
                if payload is None:
                    return
                reply = core.handle(payload)
                del payload
            finally:
                budget.give(taken[0])
            try:
                wire.send_frame(sock, reply)
            except OSError:
                return


class _ThreadingTCPServer(socketserver.ThreadingMixIn, socketserver.TCPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64


_TRANSPORTS = ("websocket", "tcp")


class PolicyServer:
    """Serve ``policy`` (a runtime.Policy) on host:port. Use as a context manager or call start()/stop()."""

    def __init__(
        self,
        policy: Any,
        host: str = "127.0.0.1",
        port: int = 0,
        transport: str = "auto",
        limits: ServerLimits = ServerLimits(),
    ):
        if transport == "auto":
            transport = "websocket" if websockets_available() else "tcp"
        if transport not in _TRANSPORTS:
            raise ValueError(f"transport must be 'websocket', 'tcp' or 'auto', got {transport!r}")
        if transport == "websocket" and not websockets_available():
            raise ImportError(
                "transport 'websocket' needs the websockets package (pip install websockets); or use transport='tcp'"
            )
        self.core = RequestHandler(policy, limits)
        self.limits = limits
        self.budget = _ByteBudget(limits.max_inflight_bytes)
        self.transport = transport
        self.host = host
        self._requested_port = port
        self._server: Any = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        if self._server is None:
            raise RuntimeError("server not started")
        if self.transport == "tcp":
            return self._server.server_address[1]
        return self._server.socket.getsockname()[1]

    @property
    def url(self) -> str:
        return f"{'ws' if self.transport == 'websocket' else 'tcp'}://{self.host}:{self.port}"

    def _make_server(self):
        if self.transport == "tcp":
            srv = _ThreadingTCPServer((self.host, self._requested_port), _TCPHandler)
            srv.core, srv.budget = self.core, self.budget
            return srv, srv.serve_forever
        from websockets.sync.server import serve

        core, budget, limits = self.core, self.budget, self.limits

        def handler(ws):
            if not core.open_connection():
                ws.send(_error_frame("ServerBusy", core.busy_message()))
                ws.close(1013, "server busy")
                return
            try:
                while True:
                    try:
                        message = ws.recv(timeout=limits.idle_timeout_s)
                    except TimeoutError:
                        ws.send(
                            _error_frame(
                                "IdleTimeout",
                                f"no message within idle_timeout_s={limits.idle_timeout_s:g}; the connection is closed",
                            )
                        )
                        ws.close(1000, "idle timeout")
                        return
                    except Exception:  # noqa: BLE001 — the peer closed or broke the connection
                        return
                    if isinstance(message, str):
                        message = b"\xc1"  # never valid msgpack: answered as a BadRequest like any undecodable frame
                    try:
                        budget.take(len(message))
                    except ServerBusy as e:
                        ws.send(_error_frame("ServerBusy", str(e)))
                        ws.close(1013, "server busy")
                        return
                    try:
                        reply = core.handle(message)
                    finally:
                        budget.give(len(message))
                    ws.send(reply)
            finally:
                core.close_connection()

        # max_size refuses an oversized message as it arrives (the library closes with 1009); max_queue=1 keeps
        # at most one received message waiting per connection, so the websocket side holds at most about
        # max_connections x 2 x max_frame_bytes.
        srv = serve(
            handler, self.host, self._requested_port, max_size=limits.max_frame_bytes, max_queue=1, compression=None
        )
        return srv, srv.serve_forever

    def bind(self) -> Callable[[], None]:
        """Open the listening socket (a port in use fails here) and return the loop that serves it."""
        self._server, loop = self._make_server()
        return loop

    def start(self) -> "PolicyServer":
        self._thread = threading.Thread(target=self.bind(), name="policy-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.bind()()

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            if self.transport == "tcp":
                self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._server, self._thread = None, None

    def __enter__(self) -> "PolicyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def _read_token(path: str | None) -> str | None:
    """The shared token from a file (first line), so it is not on the command line for `ps` to show."""
    if path is None:
        return os.environ.get("UNITAC_SERVER_TOKEN") or None
    with open(path, encoding="utf-8") as f:
        token = f.readline().strip()
    if not token:
        raise ValueError(f"--token-file {path} is empty; write the shared token on its first line")
    return token


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m unitac_jax.runtime.server",
        description="Serve a unitac_jax runtime artefact over a socket (docs/RUNTIME.md)",
    )
    ap.add_argument("--artifact", required=True)
    ap.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind; keep 127.0.0.1 and reach it through an SSH tunnel (docs/RUNTIME.md)",
    )
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--transport", default="auto", choices=("auto", *_TRANSPORTS))
    ap.add_argument("--platform", default=None, help="backend of the chunk function (default: jax's default backend)")
    ap.add_argument(
        "--controller-platform",
        default=None,
        help="backend of the 30 Hz controller, e.g. cpu to keep it from queueing behind chunks on one GPU",
    )
    d = ServerLimits()
    ap.add_argument(
        "--token-file",
        default=None,
        help="file whose first line is the shared token every request must carry (default: the "
        "UNITAC_SERVER_TOKEN environment variable; neither: no authentication)",
    )
    ap.add_argument(
        "--batch-sizes",
        default=",".join(map(str, d.batch_sizes)),
        help="comma-separated batch sizes served (others are refused; each compiles its own program)",
    )
    ap.add_argument("--max-connections", type=int, default=d.max_connections)
    ap.add_argument("--idle-timeout-s", type=float, default=d.idle_timeout_s)
    ap.add_argument("--max-frame-mb", type=float, default=d.max_frame_bytes / 2**20)
    ap.add_argument("--max-inflight-mb", type=float, default=d.max_inflight_bytes / 2**20)
    ap.add_argument(
        "--allow-nonfinite", action="store_true", help="pass NaN/inf inputs to the policy instead of refusing them"
    )
    ap.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = ap.parse_args(argv)
    from unitac_jax.runtime.artifact import ArtifactError, load_artifact

    try:
        try:
            batch_sizes = tuple(int(b) for b in args.batch_sizes.split(",") if b.strip())
        except ValueError:
            raise ValueError(f"--batch-sizes {args.batch_sizes!r} is not a comma-separated list of integers") from None
        limits = ServerLimits(
            max_connections=args.max_connections,
            idle_timeout_s=args.idle_timeout_s,
            max_frame_bytes=int(args.max_frame_mb * 2**20),
            max_inflight_bytes=int(args.max_inflight_mb * 2**20),
            batch_sizes=batch_sizes,
            allow_nonfinite=args.allow_nonfinite,
            token=_read_token(args.token_file),
        )
        policy = load_artifact(args.artifact, platform=args.platform, controller_platform=args.controller_platform)
        for b in batch_sizes:
            policy.warmup(b)
        server = PolicyServer(policy, args.host, args.port, args.transport, limits)
        loop = server.bind()
    except Exception as e:  # noqa: BLE001 — a CLI error is one line; --debug shows where it came from
        if args.debug:
            raise
        what = " ".join((str(e) if isinstance(e, ArtifactError) else f"{type(e).__name__}: {e}").split())
        print(f"error: {what} (--debug for the traceback)", file=sys.stderr)
        return 2
    auth = "shared token required" if limits.token else "NO authentication (see docs/RUNTIME.md)"
    print(
        f"serving {policy.model_name} from {args.artifact} on {server.transport} {args.host}:{server.port} "
        f"({', '.join(f'{k} on {v}' for k, v in policy.devices.items())}; batch sizes {list(batch_sizes)}; "
        f"{auth})",
        flush=True,
    )
    try:
        loop()
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

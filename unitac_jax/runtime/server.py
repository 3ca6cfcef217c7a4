"""Policy server: serves a loaded artefact to a robot computer over a local socket.

Request  {"id": any, "method": "health" | "metadata" | "chunk" | "control", "args": {...}}
Response {"id": same, "ok": true, "result": <bin: msgpack of the result>, "timing": {...}}
      or {"id": same, "ok": false, "error": {"type": "...", "message": "..."}, "timing": {...}}
The result travels as a nested msgpack payload so the server can encode it (and time and validate
that) before it commits to a reply. Every request gets a response; a malformed request, a schema violation or an exception inside the policy
becomes an error response and the server carries on. ``timing`` holds decode_ms, compute_ms, encode_ms
(encode of the result, measured before the final pack) and server_ms (receipt to reply). Transports and
framing: `unitac_jax.runtime.wire`; the websocket transport needs the ``websockets`` package, the TCP one
only the stdlib.

CLI: python -m unitac_jax.runtime.server --artifact DIR [--host 127.0.0.1] [--port 8765] [--transport websocket|tcp]
"""

from __future__ import annotations

import argparse
import socket
import socketserver
import threading
import time
from typing import Any

from unitac_jax.runtime import wire

_METHOD_ARGS = {
    "health": (),
    "metadata": (),
    "chunk": ("obs", "instruction_ids", "rng"),
    "control": ("base_chunk", "future_latents", "tactile", "step_idx"),
}


class BadRequest(ValueError):
    """The request is not one the server understands (decoding, method or arguments)."""


def websockets_available() -> bool:
    try:
        import websockets.sync.server  # noqa: F401
    except ImportError:
        return False
    return True


class RequestHandler:
    """Transport-independent core: bytes in, bytes out, never raises for a bad request."""

    def __init__(self, policy: Any):
        self.policy = policy
        self.started = time.time()
        self.requests = 0
        self.errors = 0
        self._count_lock = threading.Lock()

    def metadata(self) -> dict:
        p = self.policy
        return {
            "model_name": p.model_name,
            "schema": p.schema,
            "rates": p.manifest["rates"],
            "platforms": p.manifest["jax_export"]["platforms"],
            "exported_by": p.manifest["exported_by"],
            "has_symbolic_batch": p.has_symbolic_batch,
        }

    def health(self) -> dict:
        import jax

        return {"status": "ok", "model_name": self.policy.model_name, "uptime_s": time.time() - self.started,
                "requests": self.requests, "errors": self.errors, "backend": jax.default_backend(),
                "jax": jax.__version__}

    def _dispatch(self, request: Any) -> Any:
        if not isinstance(request, dict):
            raise BadRequest(f"request must be a map, got {type(request).__name__}")
        method = request.get("method")
        if method not in _METHOD_ARGS:
            raise BadRequest(f"unknown method {method!r}; known: {sorted(_METHOD_ARGS)}")
        args = request.get("args", {})
        if not isinstance(args, dict):
            raise BadRequest(f"'args' must be a map, got {type(args).__name__}")
        missing = [a for a in _METHOD_ARGS[method] if a not in args]
        unknown = sorted(set(args) - set(_METHOD_ARGS[method]))
        if missing or unknown:
            raise BadRequest(f"{method}: missing args {missing}, unknown args {unknown}; expects {list(_METHOD_ARGS[method])}")
        if method == "health":
            return self.health()
        if method == "metadata":
            return self.metadata()
        if method == "chunk":
            if not isinstance(args["obs"], dict):
                raise BadRequest("chunk: 'obs' must be a map of arrays")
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


class _TCPHandler(socketserver.BaseRequestHandler):
    def handle(self):
        core: RequestHandler = self.server.core  # type: ignore[attr-defined]
        sock: socket.socket = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        while True:
            try:
                payload = wire.recv_frame(sock)
            except wire.WireError as e:  # unrecoverable framing: answer once, then drop the connection
                wire.send_frame(sock, wire.pack({"id": None, "ok": False, "timing": {},
                                                 "error": {"type": "BadRequest", "message": str(e)}}))
                return
            except OSError:
                return
            if payload is None:
                return
            try:
                wire.send_frame(sock, core.handle(payload))
            except OSError:
                return


class _ThreadingTCPServer(socketserver.ThreadingMixIn, socketserver.TCPServer):
    daemon_threads = True
    allow_reuse_address = True


class PolicyServer:
    """Serve ``policy`` (a runtime.Policy) on host:port. Use as a context manager or call start()/stop()."""

    def __init__(self, policy: Any, host: str = "127.0.0.1", port: int = 0, transport: str = "auto"):
        if transport == "auto":
            transport = "websocket" if websockets_available() else "tcp"
        if transport not in ("websocket", "tcp"):
            raise ValueError(f"transport must be 'websocket', 'tcp' or 'auto', got {transport!r}")
        if transport == "websocket" and not websockets_available():
            raise ImportError("transport 'websocket' needs the websockets package (pip install websockets); "
                              "or use transport='tcp'")
        self.core = RequestHandler(policy)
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
            srv.core = self.core
            return srv, srv.serve_forever
        from websockets.sync.server import serve

        core = self.core

        def handler(ws):
            for message in ws:
                if isinstance(message, str):
                    message = b"\xc1"  # never valid msgpack: answered as a BadRequest like any undecodable frame
                ws.send(core.handle(message))

        srv = serve(handler, self.host, self._requested_port, max_size=wire.MAX_FRAME_BYTES, compression=None)
        return srv, srv.serve_forever

    def start(self) -> "PolicyServer":
        self._server, loop = self._make_server()
        self._thread = threading.Thread(target=loop, name="policy-server", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._server, loop = self._make_server()
        loop()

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


def main(argv: list[str] | None = None) -> None:
    from unitac_jax.runtime.artifact import load_artifact

    ap = argparse.ArgumentParser(description="Serve a unitac_jax runtime artefact over a local socket")
    ap.add_argument("--artifact", required=True)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--transport", default="auto", choices=("auto", "websocket", "tcp"))
    ap.add_argument("--platform", default=None, help="backend of the chunk function (default: jax's default backend)")
    ap.add_argument("--controller-platform", default=None,
                    help="backend of the 30 Hz controller, e.g. cpu to keep it from queueing behind chunks on one GPU")
    args = ap.parse_args(argv)
    policy = load_artifact(args.artifact, platform=args.platform, controller_platform=args.controller_platform)
    policy.warmup()
    server = PolicyServer(policy, args.host, args.port, args.transport)
    print(f"serving {policy.model_name} from {args.artifact} on {args.transport} {args.host}:{args.port} "
          f"({', '.join(f'{k} on {v}' for k, v in policy.devices.items())})", flush=True)
    server.serve_forever()


if __name__ == "__main__":
    main()


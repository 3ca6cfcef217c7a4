"""Load test of the policy server on loopback: many clients at once, idle clients, oversized frames, the cap.

    python -m experiments.bench.bench_server_load --selftest                 # the export self-test artefact
    python -m experiments.bench.bench_server_load --artifact DIR             # an exported artefact
    [--clients 50] [--requests 100] [--idle-clients 5] [--oversized 5] [--idle-timeout-s 2] [--method control|chunk]
    [--transport tcp|websocket] [--out experiments/results/bench_server_load/bench_server_load.json]

What it does, bounded in count and time and on 127.0.0.1 only:
  1. opens ``--idle-clients`` connections that never send anything, and ``--clients`` client connections;
     the server's connection cap is exactly their sum, so one more connection must be refused (ServerBusy);
  2. every client sends ``--requests`` requests (controller steps by default, one at a time per client, all
     clients at once) and times each round trip; a request without a successful reply counts as lost;
  3. sends ``--oversized`` frames whose header announces more than the server's max_frame_bytes: each must be
     answered with an error and its connection closed;
  4. waits for the idle connections to be closed by the server's idle timeout, and counts the threads left.
It prints a JSON report (p50/p99 round trip, lost requests, refusals, idle closes) and writes it to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import struct
import sys
import tempfile
import threading
import time
from typing import Any

import numpy as np

from unitac_jax.runtime import wire
from unitac_jax.runtime.client import PolicyClient, PolicyServerError
from unitac_jax.runtime.server import PolicyServer, ServerLimits

HOST = "127.0.0.1"  # loopback only: a load test never reaches past this machine


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    a = np.asarray(values)
    return {
        "n": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


def _read_reply(sock: socket.socket) -> dict | None:
    try:
        frame = wire.recv_frame(sock)
    except (OSError, wire.WireError):
        return None
    return None if frame is None else wire.unpack(frame)


def _closed(sock: socket.socket) -> bool:
    try:
        return sock.recv(1) == b""
    except OSError:
        return True


def run_load(
    policy: Any,
    clients: int = 50,
    requests: int = 100,
    idle_clients: int = 5,
    oversized: int = 5,
    idle_timeout_s: float = 2.0,
    method: str = "control",
    transport: str = "tcp",
    max_frame_bytes: int = 4 * 1024 * 1024,
    deadline_s: float = 300.0,
) -> dict:
    """Run the load test against a fresh server for ``policy``; return the report (see module docstring)."""
    if method not in ("control", "chunk"):
        raise ValueError(f"method must be 'control' or 'chunk', got {method!r}")
    if transport != "tcp" and (idle_clients or oversized):
        raise ValueError("idle clients and oversized frames are raw TCP sockets: use transport='tcp' with them")
    limits = ServerLimits(
        max_connections=clients + idle_clients,
        idle_timeout_s=idle_timeout_s,
        max_frame_bytes=max_frame_bytes,
        max_inflight_bytes=max(max_frame_bytes, 64 * 2**20),
    )
    ex = policy.example_inputs(1, seed=0)
    chunk = policy.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
    t_end = time.monotonic() + deadline_s
    threads_before = threading.active_count()
    report: dict[str, Any] = {
        "clients": clients,
        "requests_per_client": requests,
        "idle_clients": idle_clients,
        "oversized_frames": oversized,
        "method": method,
        "transport": transport,
        "limits": {
            "max_connections": limits.max_connections,
            "idle_timeout_s": idle_timeout_s,
            "max_frame_bytes": max_frame_bytes,
        },
    }
    with PolicyServer(policy, HOST, 0, transport, limits) as srv:
        idle = [socket.create_connection((HOST, srv.port), timeout=idle_timeout_s + 10) for _ in range(idle_clients)]
        t_idle_open = time.monotonic()
        connected = threading.Barrier(clients + 1, timeout=60)
        go = threading.Event()
        latencies: list[list[float]] = [[] for _ in range(clients)]
        lost = [0] * clients
        failures: list[str] = []

        def client(i: int) -> None:
            try:
                c = PolicyClient(srv.url, timeout_s=30)
            except OSError as e:
                lost[i] = requests
                failures.append(f"client {i}: connect: {e}")
                connected.abort()
                return
            with c:
                c.health()  # the connection is counted by the server before the cap probe
                connected.wait()
                go.wait(60)
                for _ in range(requests):
                    if time.monotonic() > t_end:
                        lost[i] += 1
                        continue
                    t0 = time.perf_counter()
                    try:
                        if method == "control":
                            c.control(
                                chunk["actions"], chunk["future_latents"], ex["obs"]["tactile"], np.array([3], np.int32)
                            )
                        else:
                            c.chunk(ex["obs"], ex["instruction_ids"], ex["rng"])
                    except (OSError, PolicyServerError, wire.WireError) as e:
                        lost[i] += 1
                        if len(failures) < 10:
                            failures.append(f"client {i}: {type(e).__name__}: {e}")
                        continue
                    latencies[i].append((time.perf_counter() - t0) * 1e3)

        workers = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(clients)]
        for w in workers:
            w.start()
        connected.wait()
        while srv.core.connections < limits.max_connections and time.monotonic() < t_end:
            time.sleep(0.01)  # the idle connections' handlers count themselves in asynchronously
        # Every slot is taken (idle + clients): one more connection must be told ServerBusy and closed.
        with socket.create_connection((HOST, srv.port), timeout=10) as extra:
            reply = _read_reply(extra)
        report["cap_refused"] = bool(reply and not reply["ok"] and reply["error"]["type"] == "ServerBusy")
        threads_loaded = threading.active_count()
        t0 = time.perf_counter()
        go.set()
        for w in workers:
            w.join(max(1.0, t_end - time.monotonic()))
        wall = time.perf_counter() - t0
        all_ms = [x for per in latencies for x in per]
        sent = clients * requests
        report.update(
            {
                "requests_sent": sent,
                "requests_ok": len(all_ms),
                "lost_requests": sent - len(all_ms),
                "round_trip_ms": _stats(all_ms),
                "requests_per_s": len(all_ms) / wall if wall > 0 else 0.0,
                "load_wall_s": wall,
                "failures": failures,
            }
        )

        refused = 0
        for _ in range(oversized):
            with socket.create_connection((HOST, srv.port), timeout=10) as s:
                s.sendall(struct.pack(">I", max_frame_bytes + 1) + b"\0" * 1024)
                r = _read_reply(s)
                refused += bool(r and not r["ok"] and "over the" in r["error"]["message"]) and _closed(s)
        report["oversized_refused"] = refused

        closed, close_after = 0, []
        for s in idle:
            r = _read_reply(s)  # the server's IdleTimeout notice, then end of stream
            if r is not None and r["error"]["type"] == "IdleTimeout" and _closed(s):
                closed += 1
                close_after.append(time.monotonic() - t_idle_open)
            s.close()
        report["idle_closed"] = closed
        report["idle_closed_after_s"] = _stats(close_after)
        with PolicyClient(srv.url) as c:
            h = c.health()
        report["server"] = {k: h[k] for k in ("requests", "errors", "connections", "refused_connections")}
        report["threads"] = {"before": threads_before, "loaded": threads_loaded, "after": threading.active_count()}
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--artifact")
    src.add_argument("--selftest", action="store_true", help="export the self-test network to a temporary artefact")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--requests", type=int, default=100)
    ap.add_argument("--idle-clients", type=int, default=5)
    ap.add_argument("--oversized", type=int, default=5)
    ap.add_argument("--idle-timeout-s", type=float, default=2.0)
    ap.add_argument("--method", choices=("control", "chunk"), default="control")
    ap.add_argument("--transport", choices=("tcp", "websocket"), default="tcp")
    ap.add_argument("--out", default="experiments/results/bench_server_load/bench_server_load.json")
    args = ap.parse_args(argv)

    from unitac_jax.runtime import load_artifact

    tmp = None
    if args.selftest:
        from unitac_jax.export import export_policy
        from unitac_jax.export.selftest_policy import VOCAB_SIZE, make_selftest_policy_functions

        tmp = tempfile.TemporaryDirectory()
        export_policy(
            make_selftest_policy_functions(),
            os.path.join(tmp.name, "art"),
            platforms=("cpu",),
            symbolic_batch=False,
            instruction_vocab_size=VOCAB_SIZE,
        )
        artifact = os.path.join(tmp.name, "art")
    else:
        artifact = args.artifact
    policy = load_artifact(artifact)
    policy.warmup()
    report = run_load(
        policy,
        args.clients,
        args.requests,
        args.idle_clients,
        args.oversized,
        args.idle_timeout_s,
        args.method,
        args.transport,
    )
    import jax

    report["machine"] = {
        "cpu": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "loadavg": os.getloadavg(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "artifact": "selftest" if args.selftest else args.artifact,
        "model": policy.model_name,
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")
    if tmp is not None:
        tmp.cleanup()
    ok = (
        report["lost_requests"] == 0
        and report["cap_refused"]
        and report["oversized_refused"] == args.oversized
        and report["idle_closed"] == args.idle_clients
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

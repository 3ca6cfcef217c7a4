"""Run in a fresh interpreter by the runtime tests: load an artefact with only the runtime importable.

Usage: python fresh_process_check.py ARTIFACT_DIR INPUTS.npz OUTPUTS.npz REPORT.json
A meta-path finder refuses the training-side packages before anything else is imported, so any import of
them anywhere in the runtime's graph fails loudly here. With UNITAC_RUNTIME_ONLY_DISTS (comma-separated
distribution names) it refuses every other installed distribution too, as if only those were installed: the
robot-side install of the `runtime` extra's list.
"""

import importlib.abc
import importlib.metadata
import json
import os
import sys

_ONLY = {d for d in os.environ.get("UNITAC_RUNTIME_ONLY_DISTS", "").split(",") if d}
_DISTS = importlib.metadata.packages_distributions() if _ONLY else {}

BLOCKED = ("flax", "optax", "orbax", "mujoco", "mcap", "tensorflow", "torch")
BLOCKED_PROJECT = ("unitac_jax.export", "unitac_jax.models", "unitac_jax.training", "unitac_jax.sim", "unitac_jax.data")


class _Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        top = name.split(".")[0]
        if top in BLOCKED or any(name == p or name.startswith(p + ".") for p in BLOCKED_PROJECT):
            raise ImportError(f"import of {name!r} blocked: the runtime must run without it")
        dists = {d.lower().replace("_", "-").replace(".", "-") for d in _DISTS.get(top, ())}
        if _ONLY and top != "unitac_jax" and dists and not dists & _ONLY:
            raise ImportError(f"import of {name!r} blocked: {sorted(dists)} is not in the runtime extra's install")
        return None


sys.meta_path.insert(0, _Blocker())


def main(artifact, inputs_path, outputs_path, report_path):
    import numpy as np

    import unitac_jax.runtime as rt
    from unitac_jax.runtime import client, loop, server, wire  # noqa: F401 — all must import without the blocked set

    try:
        import flax  # noqa: F401

        blocker_works = False
    except ImportError:
        blocker_works = True

    policy = rt.load_artifact(artifact)
    with np.load(inputs_path) as f:
        inp = {k: f[k] for k in f.files}
    out = {}
    for b in sorted({int(k.split(".")[0][1:]) for k in inp}):
        p = f"b{b}."
        obs = {k: inp[p + k] for k in ("images", "tactile", "proprio")}
        chunk = policy.chunk(obs, inp[p + "instruction_ids"], inp[p + "rng"])
        act = policy.control(inp[p + "base_chunk"], inp[p + "future_latents"], inp[p + "tactile"], inp[p + "step_idx"])
        out[p + "actions"], out[p + "future_latents"], out[p + "action"] = (
            chunk["actions"],
            chunk["future_latents"],
            act,
        )
    ref_diff = policy.check_reference()

    # The server path too: a TCP round trip inside the blocked interpreter.
    with server.PolicyServer(policy, transport="tcp") as srv, client.PolicyClient(srv.url) as c:
        health = c.health()
        p = "b1."
        remote = c.chunk(
            {k: inp[p + k] for k in ("images", "tactile", "proprio")}, inp[p + "instruction_ids"], inp[p + "rng"]
        )
        out["remote.b1.actions"] = remote["actions"]

    np.savez(outputs_path, **out)
    offending = sorted(
        m
        for m in sys.modules
        if m.split(".")[0] in BLOCKED or any(m == q or m.startswith(q + ".") for q in BLOCKED_PROJECT)
    )
    tops = {m.split(".")[0] for m in sys.modules}
    third_party = sorted(tops - set(sys.stdlib_module_names) - {"unitac_jax", "__main__"})
    with open(report_path, "w") as f:
        json.dump(
            {
                "blocker_works": blocker_works,
                "offending_modules": offending,
                "reference_diff": ref_diff,
                "third_party_modules": third_party,
                "health": health["status"],
                "warnings": policy.warnings,
            },
            f,
        )


if __name__ == "__main__":
    main(*sys.argv[1:5])

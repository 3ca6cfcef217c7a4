"""Runtime tests. `rewrite_manifest` edits an artefact's manifest for the load-check tests."""

import json
import os


def rewrite_manifest(d, edit, rehash=True):
    """Apply ``edit`` to an artefact's manifest; with ``rehash`` write manifest.sha256 to match, so the checks
    after the manifest's hash see the edit."""
    from unitac_jax.export.exporter import write_manifest_hash

    path = os.path.join(d, "manifest.json")
    with open(path) as f:
        m = json.load(f)
    edit(m)
    with open(path, "w") as f:
        json.dump(m, f)
    if rehash:
        write_manifest_hash(d)


def _norm(name):
    return name.lower().replace("_", "-").replace(".", "-")


def runtime_requirements():
    """The `runtime` extra's requirement strings, from pyproject.toml."""
    import tomllib

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    with open(os.path.join(root, "pyproject.toml"), "rb") as f:
        return tomllib.load(f)["project"]["optional-dependencies"]["runtime"]


def runtime_distributions():
    """Normalised names of the distributions `pip install <the runtime extra's list>` brings in: that list and,
    recursively, the installed distributions' own unconditional requirements."""
    import importlib.metadata as md

    from packaging.requirements import Requirement

    todo = [Requirement(r).name for r in runtime_requirements()]
    seen = set()
    while todo:
        name = _norm(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        try:
            reqs = md.requires(name) or []
        except md.PackageNotFoundError:
            continue
        for r in map(Requirement, reqs):
            if r.marker is None or r.marker.evaluate({"extra": ""}):
                todo.append(r.name)
    return seen

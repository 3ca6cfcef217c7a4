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


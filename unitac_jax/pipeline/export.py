"""The export stage: the final checkpoint as a runtime artefact in <run>/export."""

from __future__ import annotations

import os

from unitac_jax.pipeline.context import StageContext, final_params
from unitac_jax.training.distributed import is_main_process


def run_export(ctx: StageContext) -> dict:
    """The final stage's newest checkpoint -> a runtime artefact in <run>/export (jax.export, params beside).

    Only process 0 writes it. On a machine without a GPU the cuda lowering is still attempted (jax.export
    lowers for platforms it does not run on); a platform that fails to lower is recorded in the manifest.
    """
    import shutil

    from unitac_jax.export.exporter import export_from_checkpoint

    mcfg = ctx.model_config()
    stage, _ = final_params(ctx, mcfg)
    ckpt = ctx.run.path("checkpoints", stage)
    if not os.path.isdir(ckpt):
        raise FileNotFoundError(f"export: no {stage} checkpoints in {ckpt}; run --stages={stage} first")
    out = ctx.run.path("export")
    if not is_main_process():
        return {"artifact": out, "written_by": 0}
    if os.path.isdir(out):  # a re-run (e.g. --resume after an interrupted export) replaces a partial artefact
        shutil.rmtree(out)
    if ctx.cfg.model.realtime_chunking:
        print(
            "[export] note: real-time chunking is a closed-loop evaluation setting; the artefact's chunk function "
            "plans every chunk from noise alone"
        )
    manifest = export_from_checkpoint(ckpt, out, execute_steps=ctx.cfg.model.execute_steps)
    functions = {name: sorted(fn["variants"]) for name, fn in manifest["functions"].items()}
    print(
        f"[export] {stage} checkpoint -> {out} ({', '.join(manifest['jax_export']['platforms'])}); "
        f"run it with unitac_jax.runtime (docs/RUNTIME.md)"
    )
    return {"artifact": out, "stage": stage, "functions": functions}

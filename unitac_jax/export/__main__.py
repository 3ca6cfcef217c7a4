"""python -m unitac_jax.export --checkpoint DIR --out ARTIFACT_DIR [--step N] [--platforms cpu,cuda] [--overwrite]

Also: --selftest builds the artefact from the export self-test network (no checkpoint), to check a machine's
export -> runtime path end to end.
"""

import argparse
import json
import sys

from unitac_jax.export.cli import add_compile_options, comma_list, one_line


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m unitac_jax.export", description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="training checkpoint directory (Orbax, unitac_jax.training layout)")
    src.add_argument("--selftest", action="store_true", help="export the self-test network instead of a checkpoint")
    ap.add_argument("--out", required=True, help="artefact directory to create")
    ap.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    ap.add_argument("--platforms", default="cpu,cuda", help="comma-separated jax platforms to lower for")
    ap.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    ap.add_argument(
        "--num-flow-steps",
        type=int,
        default=None,
        help="Euler steps of the action flow in the chunk function (default: the checkpoint's model config)",
    )
    ap.add_argument(
        "--execute-steps",
        type=int,
        default=None,
        help="control steps the runtime executes from each chunk before replanning, 1 .. the action horizon "
        "(default: the training run's --model.execute_steps, 15 = 2 Hz)",
    )
    ap.add_argument(
        "--attention",
        choices=("xla", "cudnn"),
        default="xla",
        help="the chunk transformer's attention kernel: xla (every platform) or cudnn (cuDNN flash "
        "attention; CUDA only, so with --platforms cuda)",
    )
    add_compile_options(ap)
    ap.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = ap.parse_args(argv)
    platforms, packed = comma_list(args.platforms), comma_list(args.pack_params)
    if args.selftest and (
        args.num_flow_steps is not None or args.attention != "xla" or args.kv_cache_align != 1 or args.flow_unroll != 1
    ):
        ap.error(
            "--num-flow-steps, --attention, --kv-cache-align and --flow-unroll apply to a checkpoint's model, "
            "not to the self-test network"
        )
    try:
        manifest = _export(args, platforms, packed)
    except Exception as e:  # noqa: BLE001 — a CLI error is one line; --debug shows where it came from
        if args.debug:
            raise
        print(f"error: {type(e).__name__}: {one_line(e)} (--debug for the traceback)", file=sys.stderr)
        return 2
    summary = {
        name: {v: info.get("batch", info.get("error")) for v, info in fn["variants"].items()}
        for name, fn in manifest["functions"].items()
    }
    print(
        json.dumps(
            {
                "out": args.out,
                "model_name": manifest["model_name"],
                "inference": manifest["inference"],
                "platforms": manifest["jax_export"]["platforms"],
                "variants": summary,
            },
            indent=1,
        )
    )
    return 0


def _export(args, platforms, packed) -> dict:
    from unitac_jax.export import export_from_checkpoint, export_policy

    if args.selftest:
        from unitac_jax.export.selftest_policy import VOCAB_SIZE, make_selftest_policy_functions

        return export_policy(
            make_selftest_policy_functions(),
            args.out,
            platforms=platforms,
            overwrite=args.overwrite,
            packed_params=packed,
            instruction_vocab_size=VOCAB_SIZE,
            **({} if args.execute_steps is None else {"execute_steps": args.execute_steps}),
        )
    return export_from_checkpoint(
        args.checkpoint,
        args.out,
        step=args.step,
        platforms=platforms,
        overwrite=args.overwrite,
        num_flow_steps=args.num_flow_steps,
        attention_impl=args.attention,
        kv_cache_align=args.kv_cache_align,
        flow_unroll=args.flow_unroll,
        packed_params=packed,
        execute_steps=args.execute_steps,
    )


if __name__ == "__main__":
    sys.exit(main())

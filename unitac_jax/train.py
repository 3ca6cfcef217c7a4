"""python -m unitac_jax.train --config NAME [--field=value ...] [--resume]

Runs the UniTacVLA pipeline (synthesis or MCAP loading → VMAE pretraining → stage 1 → stage 2 →
closed-loop evaluation → export) with a named preset (`first-policy`, `quickstart`, `sim-small`, `paper`); any config
field can be overridden with --dotted.key=value (unknown keys are refused with a suggestion).
Examples:
    python -m unitac_jax.train --config first-policy                # a CPU run that learns wipe_board
    python -m unitac_jax.train --config quickstart                  # the smoke run of every stage
    python -m unitac_jax.train --config sim-small --model.variant=vision_only --run_dir=runs/vision_only
    python -m unitac_jax.train --config sim-small --resume            # continue a killed run
    python -m unitac_jax.train --config quickstart --stages=eval --resume
"""

from __future__ import annotations

import argparse
import sys

from unitac_jax.cli import add_debug_flag, run_cli

EPILOG = """exit status: 0 done; 1 a failed stage or a run dir, checkpoint or dataset that cannot be used (one line
says which; --debug for the traceback); 2 a bad option or value; 130 / 143 stopped by SIGINT (Ctrl-C) / SIGTERM
after checkpointing the stage (rerun with --resume to continue it)."""


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m unitac_jax.train",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", default="quickstart", help="preset: first-policy | quickstart | sim-small | paper")
    parser.add_argument("--resume", action="store_true", help="continue the run in --run_dir (skips finished stages)")
    parser.add_argument("--allow_config_change", action="store_true", help="resume even if the config differs")
    parser.add_argument("--print_config", action="store_true", help="print the resolved config and exit")
    add_debug_flag(parser)
    from unitac_jax.training import distributed

    distributed.add_cli_flags(parser)
    args, overrides = parser.parse_known_args(argv)

    from unitac_jax import config as config_lib
    from unitac_jax.training.config import get_preset

    # every option is checked here, before a device is touched or anything compiles (ConfigError: exit 2)
    cfg = config_lib.apply_overrides(get_preset(args.config), overrides)
    if args.print_config:
        print(config_lib.to_json(cfg))
        return 0
    try:  # before anything touches a device: one process per host joins the multi-host runtime
        distributed.from_cli_args(args)
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    from unitac_jax.pipeline.run import run_pipeline

    run_pipeline(cfg, resume=args.resume, allow_config_change=args.allow_config_change)
    return 0


if __name__ == "__main__":
    sys.exit(main())

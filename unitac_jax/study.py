"""python -m unitac_jax.study baselines|ladder|horizon|custom --config NAME --seeds 0,1,2 [--field=value ...]

The paper's tables from one command: every variant of the study trained and evaluated closed loop on the same
data over several training seeds, with one report (markdown, JSON, bar plots with Wilson intervals) whose
comparisons with the reference variant are tested at the seed level (unitac_jax.evaluation.stats.compare).

    baselines  unitac, vision_only, tacvla, vla_touch, tacmamba, unitac_dagger (reference unitac)
    ladder     abl_tactile_only → abl_queries → abl_tcot → abl_coarse → abl_fine → abl_full (reference abl_full)
    horizon    unitac with K = --horizons (default 4,6,12,16,20; reference K = 12)
    custom     the --variants given (reference: the first, or --reference)

The data is made once per seed and shared by every variant; an interrupted study resumes where it stopped
(rerun the same command: finished cells are never recomputed), and --max_cells spreads it over several short
sessions. Every other --section.field=value goes to every run (python -m unitac_jax.train's keys).
Examples:
    python -m unitac_jax.study baselines --config sim-small --seeds 0,1,2 --tasks insert_usb,wipe_board
    python -m unitac_jax.study horizon --config sim-small --seeds 0,1,2 --tasks insert_usb --eval.episodes_per_task=128
    python -m unitac_jax.study custom --config quickstart --seeds 0,1 --variants unitac,vision_only --stage1.steps=50
"""

from __future__ import annotations

import argparse
import os
import sys

from unitac_jax.cli import add_debug_flag, run_cli

EPILOG = """exit status: 0 done (or stopped at --max_cells); 1 a failed cell (one line says which; --debug for the
traceback); 2 a bad option or value; 130 / 143 stopped by SIGINT / SIGTERM (rerun the same command to resume)."""


def _ints(text: str, what: str) -> tuple[int, ...]:
    from unitac_jax.config import ConfigError

    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        example = "0,1,2" if what == "seeds" else "4,6,12,16,20"
        raise ConfigError(f"--{what}={text}: give comma-separated integers, e.g. --{what} {example}") from None


def _names(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


def _main(argv: list[str]) -> int:
    from unitac_jax.pipeline.study import STUDY_KINDS

    parser = argparse.ArgumentParser(
        prog="python -m unitac_jax.study",
        description=__doc__,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,  # --seed=3 is a config key the study refuses, not an abbreviation of --seeds
    )
    parser.add_argument("kind", help=" | ".join(STUDY_KINDS))
    parser.add_argument("--config", default="sim-small", help="training preset: quickstart | sim-small | paper")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds, comma-separated")
    parser.add_argument("--tasks", default="", help="tasks, comma-separated (default: the config's)")
    parser.add_argument("--variants", default="", help="the variants (custom), or a subset of the kind's")
    parser.add_argument("--horizons", default="4,6,12,16,20", help="horizon study: the values of K")
    parser.add_argument("--reference", default="", help="the variant every other is compared with")
    parser.add_argument("--out", default="", help="study directory (default runs/study_<kind>_<config>)")
    parser.add_argument("--max_cells", type=int, default=None, help="stop after running this many cells")
    parser.add_argument("--report_only", action="store_true", help="rewrite the report of the finished cells")
    add_debug_flag(parser)
    args, overrides = parser.parse_known_args(argv)

    from unitac_jax.config import ConfigError
    from unitac_jax.pipeline import study

    for o in overrides:
        if not o.startswith("--") or "=" not in o:
            raise ConfigError(f"{o}: not an option; config fields are --section.field=value (see --help)")
    out = args.out or os.path.join("runs", f"study_{args.kind}_{args.config}")
    spec = study.StudySpec(
        kind=args.kind,
        config=args.config,
        seeds=_ints(args.seeds, "seeds"),
        out=os.path.abspath(out),
        tasks=_names(args.tasks),
        variants=_names(args.variants),
        horizons=_ints(args.horizons, "horizons"),
        reference=args.reference,
        overrides=tuple(overrides),
    )
    study.plan_cells(spec)  # names and overrides checked before a device is touched
    study.study_config(spec)
    if args.report_only:
        report = study.write_report(spec)
        print(f"[study] report: {os.path.join(spec.out, 'report.md')} ({report['finished_cells']} cells finished)")
        return 0
    study.run_study(spec, max_cells=args.max_cells)
    return 0


if __name__ == "__main__":
    sys.exit(main())

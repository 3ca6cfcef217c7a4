"""Command-line options shared by `python -m unitac_jax.export` and the runtime benchmark: how the
functions are compiled into the artefact (same outputs either way)."""

from __future__ import annotations

import argparse


def add_compile_options(ap: argparse.ArgumentParser, scope: str = "") -> None:
    """--kv-cache-align, --flow-unroll, --pack-params; `scope` prefixes their help (e.g. which sources they
    apply to)."""
    ap.add_argument(
        "--kv-cache-align",
        type=int,
        default=1,
        help=f"{scope}pad the chunk's cached context with masked keys so cache + action tokens is a "
        "multiple of this (1: off; BackboneConfig.kv_cache_align)",
    )
    ap.add_argument(
        "--flow-unroll",
        type=int,
        default=1,
        help=f"{scope}unroll of the chunk's Euler loop (1: a loop; >= the step count: straight-line code)",
    )
    ap.add_argument(
        "--pack-params",
        default="",
        help=f"{scope}comma-separated functions (controller, chunk) whose parameters travel as one buffer "
        "per dtype instead of one array per leaf: fewer arguments for the runtime to dispatch per call",
    )


def comma_list(text: str | None) -> tuple[str, ...]:
    """'a, b,' -> ('a', 'b')."""
    return tuple(p.strip() for p in (text or "").split(",") if p.strip())


def one_line(err: BaseException, limit: int = 600) -> str:
    """An error's message on one line (jax and Orbax errors run over many), cut at `limit` characters."""
    text = " ".join(str(err).split())
    return text if len(text) <= limit else text[:limit] + "…"

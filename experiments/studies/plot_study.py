"""Plot closed-loop success from one or more study / eval JSON files, one bar per (policy, file).

    python -m experiments.studies.plot_study A.json[=LABEL] B.json[=LABEL] ... --out study.png [--title TEXT]

Accepts study_touch.py reports (their per-variant `eval` rows) and eval.json files (a list of rows). Files
become separate bars, not pooled counts: training seeds are not independent draws of one success rate,
and the spread between them is part of the answer.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from unitac_jax.evaluation.plots import plot_success


def rows_of(path: str) -> list[dict]:
    with open(path) as f:
        data = json.load(f)
    if isinstance(data, list):
        return data
    if isinstance(data, dict) and "variants" in data:
        return [r for v in data["variants"].values() for r in v.get("eval", [])]
    raise SystemExit(f"{path}: neither a study_touch report (with 'variants') nor an eval.json row list")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", help="JSON files, each optionally =LABEL (default: the file name)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)
    rows = []
    for spec in args.files:
        path, _, label = spec.partition("=")
        label = label or os.path.splitext(os.path.basename(path))[0]
        rows += [dict(r, policy=f"{r['policy']} ({label})") for r in rows_of(path)]
    rows.sort(key=lambda r: r["policy"])  # each policy's files side by side
    print(plot_success(rows, args.out, args.title))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Success of two policies across the cells of a factorial study, one panel per (task, condition).

    python -m experiments.studies.plot_factorial --task wipe_board --out grid.png \
        --cell "1x data, 1500 steps" A_seed0.json B_seed0.json \
        --cell "1x data, 3000 steps" C_seed0.json C_seed1.json ...

Each --cell names a setting and the study_touch reports (or eval.json row lists) run at it, one per training
seed. Bars show each policy's successes summed over the cell's files with their 95% Wilson interval; the
dots on a bar are the single seeds, so the seed spread stays visible next to the pooled count.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

from experiments.studies.plot_study import rows_of
from unitac_jax.evaluation.stats import wilson_interval


def _counts(files: list[str], task: str) -> dict:
    """{(policy, condition): [(successes, episodes) per file]}"""
    out = defaultdict(list)
    for path in files:
        for r in rows_of(path):
            if r["task"] == task:
                out[(r["policy"].split("/")[0], r["condition"])].append((int(r["successes"]), int(r["episodes"])))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--cell",
        nargs="+",
        action="append",
        required=True,
        metavar=("LABEL", "FILE"),
        help="a cell's label, then its report files (one per training seed)",
    )
    ap.add_argument("--task", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--title", default=None)
    args = ap.parse_args(argv)
    for cell in args.cell:
        if len(cell) < 2:
            ap.error(f"--cell {cell[0]!r}: give at least one report file after the label")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [(c[0], _counts(c[1:], args.task)) for c in args.cell]
    policies = sorted({p for _, counts in cells for p, _ in counts})
    conditions = sorted({c for _, counts in cells for _, c in counts}, key=lambda c: (c != "clean", c))
    if not policies:
        raise SystemExit(f"no rows for task {args.task!r} in the given files")
    fig, axes = plt.subplots(
        1, len(conditions), figsize=(max(4.5, 1.1 * len(cells) + 1) * len(conditions), 4.0), sharey=True, squeeze=False
    )
    width = 0.8 / len(policies)
    for ax, cond in zip(axes[0], conditions):
        for j, policy in enumerate(policies):
            for i, (_, counts) in enumerate(cells):
                runs = counts.get((policy, cond), [])
                if not runs:
                    continue
                s, n = sum(r[0] for r in runs), sum(r[1] for r in runs)
                lo, hi = wilson_interval(s, n)
                x = i + (j - (len(policies) - 1) / 2) * width
                ax.bar(x, 100 * s / n, width, color=f"C{j}", label=policy if i == 0 else None)
                ax.errorbar(
                    x, 100 * s / n, yerr=[[100 * (s / n - lo)], [100 * (hi - s / n)]], color="k", capsize=3, lw=1
                )
                ax.scatter([x] * len(runs), [100 * a / b for a, b in runs], color="k", s=8, zorder=3)
                ax.text(x, 100 * hi + 2, f"{s}/{n}", ha="center", fontsize=7)
        ax.set_xticks(range(len(cells)), [label.replace(", ", "\n") for label, _ in cells], fontsize=8)
        ax.set_title(f"{args.task}, {cond}")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("success % (pooled, 95% CI; dots = seeds)")
    axes[0][0].legend(fontsize=8, loc="upper left")
    if args.title:
        fig.suptitle(args.title, fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

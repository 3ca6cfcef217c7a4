"""Success-rate plots of closed-loop evaluation rows (`closed_loop.evaluate`'s output).

One panel per task, one group of bars per condition (clean, perturbed, ...), one bar per policy, with the
95% Wilson interval as the error bar and "successes/episodes" above each bar: comparing the full model with a
baseline at a glance is the point, and the interval says whether a difference is worth reading.
"""

from __future__ import annotations

import math
import os
from typing import Sequence


def _ordered(values: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(values))


def success_figure(rows: Sequence[dict], title: str | None = None):
    """The matplotlib Figure (Agg backend). Rows need policy, task, condition, successes, episodes,
    success_rate, ci95_low, ci95_high."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("success_figure: no evaluation rows to plot")
    missing = {"policy", "task", "condition", "successes", "episodes", "success_rate", "ci95_low", "ci95_high"} - set(
        rows[0]
    )
    if missing:
        raise ValueError(f"success_figure: evaluation rows lack {sorted(missing)} (pass closed_loop.evaluate's rows)")
    tasks = _ordered(r["task"] for r in rows)
    conditions = _ordered(r["condition"] for r in rows)
    policies = _ordered(r["policy"] for r in rows)
    by_key = {(r["task"], r["condition"], r["policy"]): r for r in rows}
    cols = min(4, len(tasks))
    nrows = math.ceil(len(tasks) / cols)
    width = 0.8 / len(policies)
    fig, axes = plt.subplots(
        nrows,
        cols,
        figsize=(1.2 + 1.1 * len(conditions) * max(2, len(policies)) * cols / 2, 3.2 * nrows),
        squeeze=False,
        sharey=True,
    )
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, task in zip(axes.flat, tasks):
        for pi, policy in enumerate(policies):
            xs, heights, err_lo, err_hi, labels = [], [], [], [], []
            for ci, condition in enumerate(conditions):
                r = by_key.get((task, condition, policy))
                if r is None:
                    continue
                xs.append(ci + (pi - (len(policies) - 1) / 2) * width)
                heights.append(100 * r["success_rate"])
                err_lo.append(100 * (r["success_rate"] - r["ci95_low"]))
                err_hi.append(100 * (r["ci95_high"] - r["success_rate"]))
                labels.append(f"{r['successes']}/{r['episodes']}")
            bars = ax.bar(
                xs,
                heights,
                width * 0.92,
                yerr=[err_lo, err_hi],
                capsize=3,
                label=policy,
                color=colours[pi % len(colours)],
                error_kw={"lw": 1},
            )
            for bar, lab, hi in zip(bars, labels, err_hi):
                ax.text(
                    bar.get_x() + bar.get_width() / 2,
                    bar.get_height() + hi + 1.5,
                    lab,
                    ha="center",
                    va="bottom",
                    fontsize=7,
                )
        ax.set_xticks(range(len(conditions)), conditions)
        ax.set_ylim(0, 112)
        ax.set_title(task)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("success % (95% CI)")
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="upper left")
    fig.suptitle(title or "closed-loop success")
    fig.tight_layout()
    return fig


def plot_success(rows: Sequence[dict], png_path: str, title: str | None = None) -> str:
    import matplotlib.pyplot as plt

    fig = success_figure(rows, title)
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path


_TRACE_LABELS = {
    "target_distance_mm": "distance to target (mm)",
    "lateral_mm": "lateral offset (mm)",
    "height_mm": "height above target (mm)",
    "covered_fraction": "waypoints covered",
    "measure_error": "in-hand error",
    "grip_command_mm": "commanded gripper opening (mm)",
    "grip_force_n": "weaker pad's normal force (N)",
    "in_hand_shift_mm": "object moved in the hand (mm)",
    "in_hand_turn_deg": "object turned in the hand (°)",
    "task_force_n": "part's force on fixture / surface (N)",
    "grasp_load_force": "grasp load / tangential limit",
    "grasp_load_torque": "grasp torque / torsional limit",
}


def plot_traces(arrays: dict, conditions: Sequence[str], png_path: str, title: str = "", dt: float = 1.0) -> str:
    """Closed-loop traces (`closed_loop.evaluate(trace_episodes=...)`): one panel per progress measure, one
    line per episode over time, coloured by condition, solid where the episode succeeded, dashed where it
    failed, with dots on the steps where that episode was being pushed.

    `arrays` maps measure names to [conditions, episodes, steps] and holds "success" [conditions, episodes]
    and, optionally, "perturbed" [conditions, episodes, steps]; vector traces such as "offset_mm"
    [conditions, episodes, steps, 3] are left out of the plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    measures = [k for k in arrays if k not in ("success", "perturbed") and np.ndim(arrays[k]) == 3]
    if not measures:
        raise ValueError(
            f"plot_traces: no progress measure to plot (arrays hold only {sorted(arrays)}); the task defines none"
        )
    success = np.asarray(arrays["success"], bool)
    n_cols = min(len(measures), 3)  # progress and grasp measures: up to two rows of three
    n_rows = -(-len(measures) // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(4.2 * n_cols, 3.2 * n_rows), squeeze=False)
    for ax in axes.flat[len(measures) :]:
        ax.set_visible(False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, name in zip(axes.flat, measures):
        values = np.asarray(arrays[name], float)
        t = dt * (1 + np.arange(values.shape[-1]))
        pushed = np.asarray(arrays.get("perturbed", np.zeros(values.shape, bool)), bool)
        for ci, condition in enumerate(conditions):
            colour = colours[ci % len(colours)]
            for ei in range(values.shape[1]):
                ax.plot(
                    t,
                    values[ci, ei],
                    color=colour,
                    lw=1,
                    alpha=0.8,
                    ls="-" if success[ci, ei] else "--",
                    label=condition if ei == 0 else None,
                )
                on = pushed[ci, ei]
                ax.plot(t[on], values[ci, ei][on], ".", color=colour, ms=3)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(_TRACE_LABELS.get(name, name))
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title + "  (solid: succeeded, dashed: failed)", fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    fig.savefig(png_path, dpi=100)
    plt.close(fig)
    return png_path


def plot_rounds(rounds: Sequence[dict], losses: Sequence[Sequence[tuple[int, float]]], png_path: str) -> str:
    """DAgger's per-round curves (pipeline/dagger.py): left, each round's fine-tune loss over its steps, one
    line per round; right, per task the closed-loop success of that round's rollouts (all of them, and those
    the expert never took over, when there are any) against the round. `rounds`: the rounds' summaries
    {"round", "beta", "rollouts": {task: {"success", "student_only_success"}}}; `losses`: (step, loss) per round."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_succ) = plt.subplots(1, 2, figsize=(10, 3.8))
    for summary, curve in zip(rounds, losses):
        if curve:
            steps, values = zip(*curve)
            ax_loss.plot(steps, values, marker=".", label=f"round {summary['round']} (β {summary['beta']:.2f})")
    ax_loss.set_xlabel("fine-tune step")
    ax_loss.set_ylabel("stage-1 loss")
    ax_loss.set_title("fine-tune loss per round")
    if any(losses):
        ax_loss.legend(fontsize=8)
    r = [s["round"] for s in rounds]
    tasks = _ordered([t for s in rounds for t in s["rollouts"]])
    for task in tasks:
        succ = [100 * s["rollouts"].get(task, {}).get("success", math.nan) for s in rounds]
        line = ax_succ.plot(r, succ, marker="o", label=f"{task} (all rollouts)")[0]
        own = [s["rollouts"].get(task, {}).get("student_only_success") for s in rounds]
        if any(v is not None for v in own):
            ax_succ.plot(
                r,
                [math.nan if v is None else 100 * v for v in own],
                marker="x",
                linestyle="--",
                color=line.get_color(),
                label=f"{task} (student alone)",
            )
    ax_succ.set_xlabel("round")
    ax_succ.set_ylabel("success (%)")
    ax_succ.set_ylim(-5, 105)
    ax_succ.set_xticks(r)
    ax_succ.set_title("closed-loop success of the round's rollouts")
    ax_succ.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
    return png_path

"""Inspect an episode file or a dataset directory: check it, summarise it on stdout, optionally plot one episode.

    python -m unitac_jax.data.inspect FILE.mcap [--png OUT.png]
    python -m unitac_jax.data.inspect DATASET_DIR [--png OUT.png] [--episode N]

Every file is checked whole before anything is summarised (its structure, every chunk against its CRC, the
data-section CRC: `mcap.verify`), because the summary reads only the index, the labels and the perturbations
and would describe a file whose other chunks are damaged as healthy. The summary lists episodes, steps,
duration, topics with message counts, metadata (tasks, success, perturbation profiles) and a histogram of
every label. The PNG shows one episode's tactile fields over time (both pads, normal deformation and shear,
at evenly spaced steps), per-pad force curves, and the labels as a timeline.

Exit status: 0 for a healthy file or dataset; 1 for a damaged or unreadable one (one line on stderr per
damaged file, naming it and the damaged chunk's topics); 2 for bad usage (no such path, a directory without
episode files, bad arguments). Errors are one line; --debug raises them with their traceback instead.
"""

import argparse
import collections
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from unitac_jax.data import mcap
from unitac_jax.data.episode import Episode, EpisodeMeta
from unitac_jax.schema import CAMERAS, CONTROL_HZ, DOMINANT_MODALITIES, INTENSITIES, PADS, SLIP_RISKS, STAGES

_CATEGORICAL = (
    ("stage", STAGES),
    ("intensity_level", INTENSITIES),
    ("slip_risk", SLIP_RISKS),
    ("dominant", DOMINANT_MODALITIES),
)


class UsageError(ValueError):
    """The target is no episode file or dataset directory (exit status 2, not the data's fault)."""


def episode_files(target: Path) -> list[Path]:
    """The episode files of a target: the file itself, or a dataset directory's files (index.json or a scan)."""
    if not target.exists():
        raise UsageError(f"{target} does not exist; pass an episode .mcap file or a dataset directory")
    if not target.is_dir():
        return [target]
    paths = mcap.Dataset(target).paths
    if not paths:
        raise UsageError(
            f"{target} holds no episode files (no *.mcap, no {mcap.INDEX_FILE} entries); pass a "
            "directory that `python -m unitac_jax.synth` or `mcap.write_episodes` wrote"
        )
    return paths


def damaged_files(paths: Sequence[Path]) -> list[mcap.DatasetError]:
    """One error for each file that fails `mcap.verify` (all are checked, so every damaged one is named)."""
    errors = []
    for path in paths:
        try:
            mcap.verify(path)
        except mcap.DatasetError as e:
            errors.append(e)
    return errors


def label_histogram(paths: Sequence[Path]) -> dict[str, collections.Counter]:
    """Counts of every label value (and of visible / perturbed / recovery steps) over the files."""
    hist: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for path in paths:
        ep, _ = mcap.read_episode(path, topics=["/labels", "/perturbation"])
        lab = ep.labels
        for name, vocab in _CATEGORICAL:
            values = np.asarray(getattr(lab, name))
            for i, v in enumerate(vocab):
                hist[name][v] += int((values == i).sum())
        for c, cam in enumerate(CAMERAS):
            hist["visible"][cam] += int(lab.visible[:, c].sum())
        hist["flags"]["perturbed"] += int(ep.perturbed.sum())
        hist["flags"]["recovery"] += int(ep.recovery.sum())
        hist["flags"]["steps"] += int(ep.time_ns.shape[0])
    return hist


def summary(target: Path, paths: Sequence[Path]) -> str:
    """The summary of `paths`, the episode files of `target`."""
    infos = [mcap.describe(p) for p in paths]
    steps = sum(int(i["metadata"].get("num_steps", 0)) for i in infos)
    topics: dict[str, list] = {}
    for info in infos:
        for name, t in info["topics"].items():
            entry = topics.setdefault(name, [t["schema"], 0])
            entry[1] += t["messages"] or 0
    metas: list[EpisodeMeta] = [i["meta"] for i in infos]
    lines = [
        f"{target}",
        f"  episodes: {len(paths)}   steps: {steps}   duration: {steps / CONTROL_HZ:.1f} s at {CONTROL_HZ} Hz   "
        f"size: {sum(i['bytes'] for i in infos) / 1e6:.1f} MB",
        "  topics:",
    ]
    lines += [f"    {name:30s} {schema:22s} {count:8d} messages" for name, (schema, count) in topics.items()]
    tasks = collections.Counter(m.task for m in metas)
    profiles = collections.Counter(m.perturbation_profile for m in metas)
    specs = collections.Counter(f"images {m.obs_spec.image_hw} tactile {m.obs_spec.tactile_hw}" for m in metas)
    lines += [
        "  metadata:",
        f"    tasks: {dict(tasks)}",
        f"    perturbation profiles: {dict(profiles)}",
        f"    success: {sum(m.success for m in metas)}/{len(metas)}   expert success: {sum(m.expert_success for m in metas)}/{len(metas)}",
        f"    obs spec: {dict(specs)}",
        f"    scene MJCF attached: {sum(m.scene_mjcf is not None for m in metas)}/{len(metas)}",
    ]
    if len(metas) == 1:
        m = metas[0]
        lines.append(f"    instruction: {m.instruction!r}   seed: {m.seed}   extra: {dict(m.extra)}")
    hist = label_histogram(paths)
    total = max(hist["flags"]["steps"], 1)
    lines.append("  labels (steps, %):")
    for name in [n for n, _ in _CATEGORICAL] + ["visible", "flags"]:
        items = [(k, v) for k, v in hist[name].items() if not (name == "flags" and k == "steps")]
        lines.append(f"    {name:16s} " + "  ".join(f"{k} {v} ({100 * v / total:.0f}%)" for k, v in items))
    return "\n".join(lines)


def _runs(values: np.ndarray) -> list[tuple[int, int, int]]:
    """(start, length, value) of each run of equal values."""
    change = np.flatnonzero(np.diff(values)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(values)]])
    return [(int(s), int(e - s), int(values[s])) for s, e in zip(starts, ends)]


def plot_episode(episode: Episode, meta: EpisodeMeta, out: Path, frames: int = 6) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    tac = np.asarray(episode.tactile)  # [T, 2, H, W, 3]
    steps = tac.shape[0]
    t_sec = (np.asarray(episode.time_ns) - int(episode.time_ns[0])) / 1e9
    picks = np.unique(np.linspace(0, steps - 1, min(frames, steps)).round().astype(int))
    vmax_n = float(np.abs(tac[..., 0]).max()) or 1.0
    shear = np.linalg.norm(tac[..., 1:], axis=-1)
    vmax_s = float(shear.max()) or 1.0

    fig = plt.figure(figsize=(2.2 * len(picks) + 2.5, 13))
    grid = fig.add_gridspec(6, len(picks), height_ratios=[1, 1, 1, 1, 1.3, 1.9], hspace=0.5)
    for p, pad in enumerate(PADS):
        normal_row, shear_row = [], []
        for c, t in enumerate(picks):
            ax = fig.add_subplot(grid[2 * p, c])
            im_n = ax.imshow(tac[t, p, :, :, 0], cmap="RdBu_r", vmin=-vmax_n, vmax=vmax_n)
            ax.set_title(f"{pad} normal  t={t_sec[t]:.2f}s", fontsize=8)
            ax.set_xticks([]), ax.set_yticks([])
            normal_row.append(ax)
            ax = fig.add_subplot(grid[2 * p + 1, c])
            im_s = ax.imshow(shear[t, p], cmap="magma", vmin=0, vmax=vmax_s)
            h, w = shear.shape[2:4]
            step = max(1, min(h, w) // 8)
            yy, xx = np.mgrid[0:h:step, 0:w:step]
            ax.quiver(
                xx,
                yy,
                tac[t, p, ::step, ::step, 1],
                -tac[t, p, ::step, ::step, 2],
                color="cyan",
                scale=vmax_s * 5,
                width=0.008,
            )
            ax.set_title(f"{pad} shear  t={t_sec[t]:.2f}s", fontsize=8)
            ax.set_xticks([]), ax.set_yticks([])
            shear_row.append(ax)
        fig.colorbar(im_n, ax=normal_row, fraction=0.015, pad=0.01, label="normal")
        fig.colorbar(im_s, ax=shear_row, fraction=0.015, pad=0.01, label="|shear|")

    ax = fig.add_subplot(grid[4, :])
    for p, pad in enumerate(PADS):
        ax.plot(t_sec, tac[:, p, ..., 0].mean(axis=(1, 2)), label=f"{pad}: mean normal")
        ax.plot(t_sec, shear[:, p].mean(axis=(1, 2)), "--", label=f"{pad}: mean |shear|")
    ax2 = ax.twinx()
    wrench = np.asarray(episode.pad_wrench)
    for p, pad in enumerate(PADS):
        ax2.plot(t_sec, wrench[:, p, 2], ":", lw=1.5, label=f"{pad}: fn (N)")
    ax.set_xlim(t_sec[0], t_sec[-1])
    ax.set_ylabel("tactile field")
    ax2.set_ylabel("pad normal force (N)")
    ax.legend(loc="upper left", fontsize=7, ncol=2)
    ax2.legend(loc="upper right", fontsize=7)
    for t in picks:
        ax.axvline(t_sec[t], color="gray", lw=0.5)

    ax = fig.add_subplot(grid[5, :])
    lab = episode.labels
    rows = [(name, np.asarray(getattr(lab, name)), vocab) for name, vocab in _CATEGORICAL]
    rows += [
        (f"visible {cam}", np.asarray(lab.visible[:, c], int), ("occluded", "visible")) for c, cam in enumerate(CAMERAS)
    ]
    rows += [
        ("perturbed", np.asarray(episode.perturbed, int), ("no", "yes")),
        ("recovery", np.asarray(episode.recovery, int), ("no", "yes")),
    ]
    dt = 1.0 / CONTROL_HZ
    cmap = plt.get_cmap("viridis")
    handles = []
    for r, (name, values, vocab) in enumerate(rows):
        colours = [cmap(i / max(len(vocab) - 1, 1)) for i in range(len(vocab))]
        for start, length, v in _runs(values):
            ax.broken_barh([(t_sec[start], length * dt)], (r - 0.4, 0.8), color=colours[v])
        handles.append(Patch(color="none", label=f"{name}:"))
        handles += [Patch(color=colours[i], label=v) for i, v in enumerate(vocab)]
    ax.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)
    ax.set_xlim(t_sec[0], t_sec[-1] + dt)
    ax.set_xlabel("time (s)")
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=6, ncol=2, frameon=False)
    ax.set_title("labels", fontsize=9)

    fig.suptitle(
        f"{meta.task} — seed {meta.seed}, {meta.perturbation_profile}, success {meta.success}\n{meta.instruction}",
        fontsize=11,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90, bbox_inches="tight")
    plt.close(fig)
    return out


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, as every error of this CLI (argparse adds the usage text)
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).splitlines())


def main(argv: Sequence[str] | None = None) -> int:
    parser = _Parser(prog="python -m unitac_jax.data.inspect", description=__doc__.split("\n")[0])
    parser.add_argument("target", type=Path, help="an episode .mcap file or a dataset directory")
    parser.add_argument("--png", type=Path, default=None, help="write a PNG of one episode's tactile fields and labels")
    parser.add_argument("--episode", type=int, default=0, help="which episode of a directory to plot (default 0)")
    parser.add_argument("--debug", action="store_true", help="raise errors with their traceback")
    args = parser.parse_args(argv)
    try:
        paths = episode_files(args.target)
        damaged = damaged_files(paths)
        if damaged:
            if args.debug:
                raise damaged[0]
            for e in damaged:
                print(f"error: {_one_line(e)}", file=sys.stderr)
            return 1
        print(summary(args.target, paths))
        if args.png is not None:
            if not 0 <= args.episode < len(paths):
                raise UsageError(f"--episode {args.episode} out of range; {args.target} has {len(paths)} episode(s)")
            episode, meta = mcap.read_episode(paths[args.episode])
            print(f"wrote {plot_episode(episode, meta, args.png)} (episode {args.episode}: {paths[args.episode].name})")
    except UsageError as e:
        if args.debug:
            raise
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 — a CLI error is one line; --debug shows the traceback
        if args.debug:
            raise
        known = isinstance(e, (mcap.DatasetError, OSError))  # their messages name the file and what is wrong
        detail = _one_line(e) if known else f"{type(e).__name__}: {_one_line(e)} (--debug shows the traceback)"
        print(f"error: {detail}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

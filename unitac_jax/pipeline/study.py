"""A study: several variants trained and evaluated closed loop on the same data, over several training seeds,
reported as one table with seed-level statistics (`python -m unitac_jax.study`, docs/STUDIES.md).

Layout of a study directory:

    study.json                    what the study is (kind, config, overrides, tasks): a rerun must match it
    data/seed<s>/                 one synth-only run per seed; its data/ (MCAP) is every variant's dataset
    runs/<model>/seed<s>/         one training run per trained model and seed (stages vmae → stage1 → stage2 → eval)
    cells/<cell>__seed<s>.json    a finished cell: its evaluation rows, per-scene successes included
    report.{md,json,png}          the report of every finished cell

A cell is one (variant, seed). It is finished once its cells/ file exists; a rerun never recomputes a finished
cell, and an interrupted cell continues where its run stopped (`run_pipeline(resume=True)`: finished stages are
skipped, a training stage continues from its newest checkpoint). The seed is the training seed (`--seed`, which
also seeds the synthesised demonstrations); every variant of a seed is evaluated on the same scenes, so the
comparison against the reference variant is paired on seeds and scenes (`evaluation.stats.compare`).

`unitac_dagger` (UniTacVLA†) is not trained: its cell evaluates the seed's `unitac` run with
`--eval.drop_tactile=true` (trained with touch, none at inference).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any, Callable, Sequence

import numpy as np

from unitac_jax import config as config_lib
from unitac_jax.config import ConfigError, check_choice
from unitac_jax.evaluation import stats
from unitac_jax.models import variants
from unitac_jax.pipeline.run import run_pipeline, write_json

STUDY_KINDS = ("baselines", "ladder", "horizon", "custom")
HORIZON_GRID = (4, 6, 12, 16, 20)  # the paper's sweep of K
NO_TOUCH = "unitac_dagger"  # the cell that evaluates the unitac run without touch
# The study sets these per cell (seed, run dir, the shared dataset, the stages): a user override would be lost.
STUDY_KEYS = (
    "seed",
    "run_dir",
    "data.source",
    "data.mcap_dir",
    "data.write_mcap",
    "model.variant",
    "eval.drop_tactile",
)
# The parts of study.json a rerun may change: which cells it holds (seeds, variants, horizons, the reference).
_FREE_ON_RERUN = ("seeds", "variants", "horizons", "reference", "max_cells")


@dataclasses.dataclass(frozen=True)
class Cell:
    """One column of the report: `variant` trained (with `overrides`), evaluated with or without touch."""

    name: str
    variant: str
    overrides: tuple[str, ...] = ()
    no_touch: bool = False

    @property
    def model(self) -> str:
        """The trained model's run name: cells that evaluate one trained model differently share it."""
        return "unitac" if self.no_touch else self.name


@dataclasses.dataclass(frozen=True)
class StudySpec:
    kind: str
    config: str
    seeds: tuple[int, ...]
    out: str
    tasks: tuple[str, ...] = ()  # () = the config's
    variants: tuple[str, ...] = ()  # () = the kind's own list
    horizons: tuple[int, ...] = HORIZON_GRID
    reference: str = ""  # "" = the kind's reference cell
    overrides: tuple[str, ...] = ()  # --section.field=value for every run

    def __post_init__(self):
        check_choice(self.kind, STUDY_KINDS, "study kind")
        if not self.seeds:
            raise ConfigError("--seeds: give at least one training seed, e.g. --seeds 0,1,2")
        if len(set(self.seeds)) != len(self.seeds):
            raise ConfigError(f"--seeds {list(self.seeds)}: a seed is repeated")
        for o in self.overrides:
            key = o.lstrip("-").split("=", 1)[0]
            if key in STUDY_KEYS:
                raise ConfigError(f"--{key}: the study sets it for every cell; drop it (seeds: --seeds)")
        if self.kind == "custom" and not self.variants:
            raise ConfigError("study custom: name the variants, e.g. --variants unitac,vision_only")


def _cell(name: str) -> Cell:
    if name == NO_TOUCH:
        return Cell(name, "unitac", no_touch=True)
    check_choice(name, variants.VARIANTS, "variant")
    return Cell(name, name)


def plan_cells(spec: StudySpec) -> tuple[list[Cell], str]:
    """(the study's cells in run order, the reference cell's name). A cell that evaluates another's trained
    model (unitac_dagger on unitac) comes after it."""
    if spec.kind == "horizon":
        for k in spec.horizons:
            if k < 1:
                raise ConfigError(f"--horizons: K must be >= 1, got {k}")
        cells = [Cell(f"unitac_K{k}", "unitac", (f"--model.tactile_horizon={k}",)) for k in spec.horizons]
        default = 12 if 12 in spec.horizons else spec.horizons[0]
        reference = spec.reference or f"unitac_K{default}"
    else:
        names = {
            "baselines": ("unitac",) + variants.BASELINES,
            "ladder": variants.ABLATION_LADDER,
            "custom": spec.variants,
        }[spec.kind]
        if spec.variants and spec.kind != "custom":
            for v in spec.variants:
                check_choice(v, names, f"{spec.kind} variant")
            names = tuple(v for v in names if v in spec.variants)
        cells = [_cell(n) for n in names]
        reference = spec.reference or {"baselines": "unitac", "ladder": "abl_full"}.get(spec.kind, names[0])
        if reference not in names:
            reference = names[0]
    check_choice(reference, [c.name for c in cells], "reference variant")
    cells.sort(key=lambda c: c.no_touch)  # the trained models first
    return cells, reference


def _spec_dict(spec: StudySpec) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(spec)))


def _check_study_dir(spec: StudySpec) -> None:
    os.makedirs(os.path.join(spec.out, "cells"), exist_ok=True)
    path = os.path.join(spec.out, "study.json")
    new = _spec_dict(spec)
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k) and k not in _FREE_ON_RERUN)
        if diff:
            raise ConfigError(
                f"{path}: this study was made with other {', '.join(diff)} ({', '.join(str(old.get(k)) for k in diff)}); "
                "rerun with the same options or choose another --out"
            )
    write_json(path, new)


def _train_config(spec: StudySpec, seed: int, run_dir: str, extra: Sequence[str]):
    from unitac_jax.training.config import get_preset

    tasks = [f"--data.tasks={','.join(spec.tasks)}"] if spec.tasks else []
    forced = [f"--seed={seed}", f"--run_dir={run_dir}", *extra]
    # a study scores the T-CoT of every variant that writes one, unless the user's overrides say otherwise
    return config_lib.apply_overrides(
        get_preset(spec.config), ["--eval.score_tcot=true", *spec.overrides, *tasks, *forced]
    )


def study_config(spec: StudySpec):
    """The study's training config with the user's overrides (checked before anything runs)."""
    return _train_config(spec, spec.seeds[0], os.path.join(spec.out, "check"), [])


def ensure_data(spec: StudySpec, seed: int, log: Callable[[str], None] = print) -> str:
    """The dataset directory of `seed`: synthesised once (a synth-only run, resumable), or the user's own
    --data.mcap_dir for every seed."""
    cfg = study_config(spec)
    if cfg.data.source == "mcap":
        return cfg.data.mcap_dir
    run_dir = os.path.join(spec.out, "data", f"seed{seed}")
    data = _train_config(spec, seed, run_dir, ["--stages=synth", "--data.write_mcap=true"])
    done = os.path.exists(os.path.join(run_dir, "stages", "synth.json"))
    log(f"[study] seed {seed}: data {'made earlier' if done else 'synthesising'} in {run_dir}")
    if not done:
        run_pipeline(data, resume=True)
    return os.path.join(run_dir, "data")


def cell_path(spec: StudySpec, cell: Cell, seed: int) -> str:
    return os.path.join(spec.out, "cells", f"{cell.name}__seed{seed}.json")


def run_cell(spec: StudySpec, cell: Cell, seed: int, data_dir: str) -> list[dict]:
    """Train (or continue training) the cell's model on the seed's data and evaluate it: the eval rows."""
    base = study_config(spec)
    stages = [s for s in base.stages if s not in ("synth", "export")]
    train_stages = [s for s in stages if s != "eval"]
    run_dir = os.path.join(spec.out, "runs", cell.model, f"seed{seed}")
    common = [
        f"--model.variant={cell.variant}",
        *cell.overrides,
        "--data.source=mcap",
        f"--data.mcap_dir={os.path.abspath(data_dir)}",
    ]
    if cell.no_touch:  # the trained unitac model (trained here if its own cell has not run), then evaluated
        if train_stages:
            run_pipeline(_train_config(spec, seed, run_dir, [*common, f"--stages={','.join(train_stages)}"]), True)
        cfg = _train_config(spec, seed, run_dir, [*common, "--stages=eval", "--eval.drop_tactile=true"])
    else:
        cfg = _train_config(spec, seed, run_dir, [*common, f"--stages={','.join(train_stages + ['eval'])}"])
    results = run_pipeline(cfg, resume=True)
    return results["eval"]["rows"]


def run_study(spec: StudySpec, max_cells: int | None = None, log: Callable[[str], None] = print) -> dict:
    """Run every unfinished cell (seed by seed, the seed's data first), then write the report. `max_cells`: stop
    after running that many cells (a study spread over several short sessions). -> the report dict."""
    cells, reference = plan_cells(spec)
    study_config(spec)  # every override checked before anything runs
    _check_study_dir(spec)
    ran = 0
    for seed in spec.seeds:
        todo = [c for c in cells if not os.path.exists(cell_path(spec, c, seed))]
        for c in cells:
            if c not in todo:
                log(f"[study] {c.name} seed {seed}: finished earlier ({cell_path(spec, c, seed)})")
        if not todo:
            continue
        if max_cells is not None and ran >= max_cells:
            break
        data_dir = ensure_data(spec, seed, log)
        for c in todo:
            if max_cells is not None and ran >= max_cells:
                break
            log(f"[study] {c.name} seed {seed}: running")
            t0 = time.perf_counter()
            rows = run_cell(spec, c, seed, data_dir)
            record = {"cell": dataclasses.asdict(c), "seed": seed, "rows": rows, "wall_s": time.perf_counter() - t0}
            write_json(cell_path(spec, c, seed), record)
            ran += 1
            write_report(spec, cells, reference)  # a study stopped anywhere has the report of what finished
    report = write_report(spec, cells, reference)
    log(f"[study] report: {os.path.join(spec.out, 'report.md')} ({report['finished_cells']} cells finished)")
    return report


# ---- the report -------------------------------------------------------------------------------------------------
def _load_cells(spec: StudySpec, cells: Sequence[Cell]) -> dict[tuple[str, int], list[dict]]:
    out = {}
    for c in cells:
        for s in spec.seeds:
            p = cell_path(spec, c, s)
            if os.path.exists(p):
                with open(p) as f:
                    out[(c.name, s)] = json.load(f)["rows"]
    return out


def _successes(rows: list[dict], task: str, condition: str) -> np.ndarray | None:
    for r in rows:
        if r["task"] == task and r["condition"] == condition:
            return np.asarray(r["episode_success"], bool)
    return None


def summarise(spec: StudySpec, cells: Sequence[Cell], reference: str, done: dict) -> dict:
    """Per task × condition × cell: pooled Wilson interval, per-seed rates, the seed-level comparison with the
    reference (over the seeds both have finished), T-CoT scores where the rows carry them."""
    keys = []
    for rows in done.values():
        for r in rows:
            if (r["task"], r["condition"]) not in keys:
                keys.append((r["task"], r["condition"]))
    table = []
    for task, condition in keys:
        per_cell = {}
        for c in cells:
            arrays = {s: _successes(done[(c.name, s)], task, condition) for s in spec.seeds if (c.name, s) in done}
            per_cell[c.name] = {s: a for s, a in arrays.items() if a is not None}
        ref = per_cell.get(reference, {})
        for c in cells:
            by_seed = per_cell[c.name]
            if not by_seed:
                continue
            k = int(sum(a.sum() for a in by_seed.values()))
            n = int(sum(a.size for a in by_seed.values()))
            lo, hi = stats.wilson_interval(k, n)
            entry: dict[str, Any] = {
                "policy": c.name,
                "task": task,
                "condition": condition,
                "seeds": sorted(by_seed),
                "scenes_per_seed": sorted({int(a.size) for a in by_seed.values()}),
                "successes": k,
                "episodes": n,
                "success_rate": k / max(n, 1),
                "ci95_low": lo,
                "ci95_high": hi,
                "per_seed_rate": {str(s): float(a.mean()) for s, a in by_seed.items()},
            }
            tcot = [
                r.get("tcot_score")
                for s in by_seed
                for r in done[(c.name, s)]
                if r["task"] == task and r["condition"] == condition and r.get("tcot_score")
            ]
            if tcot:
                entry["tcot_score"] = _mean_scores(tcot)
            shared = [s for s in by_seed if s in ref and ref[s].size == by_seed[s].size]
            if c.name != reference and shared:
                a = np.stack([by_seed[s] for s in shared])
                b = np.stack([ref[s] for s in shared])
                entry["vs_reference"] = dict(stats.compare(a, b), reference=reference, seeds=shared)
            table.append(entry)
    return {
        "spec": _spec_dict(spec),
        "reference": reference,
        "cells": [dataclasses.asdict(c) for c in cells],
        "finished_cells": len(done),
        "expected_cells": len(cells) * len(spec.seeds),
        "table": table,
    }


def _mean_scores(scores: list[dict]) -> dict:
    """Per-field means of T-CoT score dicts (each {field: accuracy}), weighted by their `n`."""
    total = sum(s.get("n", 1) for s in scores)
    fields = {k for s in scores for k in s if k != "n"}
    return {
        **{k: sum(s.get(k, 0.0) * s.get("n", 1) for s in scores if k in s) / max(total, 1) for k in sorted(fields)},
        "n": total,
    }


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def report_markdown(report: dict) -> str:
    spec = report["spec"]
    lines = [
        f"# Study `{spec['kind']}` on `{spec['config']}`",
        "",
        f"Seeds {spec['seeds']}; overrides `{' '.join(spec['overrides']) or '(none)'}`; reference "
        f"`{report['reference']}`; {report['finished_cells']}/{report['expected_cells']} cells finished.",
        "",
        "Success pools every finished seed's scenes (Wilson 95% interval over seeds × scenes). The comparison with "
        "the reference is at the seed level, paired on seeds and scenes: mean per-seed difference, paired t over "
        "seeds, exact sign-flip p over seeds, hierarchical bootstrap (seeds, then scenes) 95% CI, and McNemar's "
        "exact p per seed. n = seeds × scenes per seed beside every figure.",
        "",
        "| task | condition | variant | n | success | 95% CI | per seed | vs reference (pp) | p (paired t) "
        "| p (sign flip) | bootstrap 95% CI (pp) | McNemar p per seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in report["table"]:
        n = f"{len(e['seeds'])} × {'/'.join(map(str, e['scenes_per_seed']))}"
        per_seed = ", ".join(f"{s}: {100 * v:.0f}%" for s, v in e["per_seed_rate"].items())
        cmp = e.get("vs_reference")
        if cmp:
            sl, bs = cmp["seed_level"], cmp["bootstrap"]
            cmp_cells = [
                f"{100 * sl['mean_diff']:+.1f} (n = {sl['seeds']} × {sl['scenes_per_seed']})",
                f"{sl['p_t']:.3g}",
                f"{sl.get('p_sign_flip', float('nan')):.3g}",
                f"[{100 * bs['ci_low']:+.1f}, {100 * bs['ci_high']:+.1f}]",
                ", ".join(f"{m['p']:.3g}" for m in cmp["mcnemar_per_seed"]),
            ]
        else:
            cmp_cells = ["reference" if e["policy"] == report["reference"] else "—", "", "", "", ""]
        lines.append(
            "| "
            + " | ".join(
                [
                    e["task"],
                    e["condition"],
                    e["policy"],
                    n,
                    f"{_pct(e['success_rate'])} ({e['successes']}/{e['episodes']})",
                    f"{_pct(e['ci95_low'])}–{_pct(e['ci95_high'])}",
                    per_seed,
                    *cmp_cells,
                ]
            )
            + " |"
        )
    scored = [e for e in report["table"] if "tcot_score" in e]
    if scored:
        fields = sorted({k for e in scored for k in e["tcot_score"] if k != "n"})
        lines += ["", "## T-CoT against the sim's contact labels", ""]
        lines.append("| task | condition | variant | n (texts) | " + " | ".join(fields) + " |")
        lines.append("|---|---|---|---|" + "---|" * len(fields))
        for e in scored:
            sc = e["tcot_score"]
            vals = [_score_cell(f, sc[f]) if f in sc else "" for f in fields]
            lines.append(f"| {e['task']} | {e['condition']} | {e['policy']} | {sc['n']} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def _score_cell(field: str, value: float) -> str:
    return f"{value:.2f} levels" if field.endswith("_mean_abs_error") else f"{100 * value:.1f}%"


def write_report(spec: StudySpec, cells: Sequence[Cell] | None = None, reference: str | None = None) -> dict:
    """report.json, report.md and report.png (bars with Wilson intervals, n in the title) of the finished cells."""
    if cells is None or reference is None:
        cells, reference = plan_cells(spec)
    report = summarise(spec, cells, reference, _load_cells(spec, cells))
    write_json(os.path.join(spec.out, "report.json"), report)
    with open(os.path.join(spec.out, "report.md"), "w") as f:
        f.write(report_markdown(report))
    if report["table"]:
        from unitac_jax.evaluation.plots import plot_success

        seeds = sorted({s for e in report["table"] for s in e["seeds"]})
        scenes = sorted({j for e in report["table"] for j in e["scenes_per_seed"]})
        title = (
            f"study {spec.kind} ({spec.config}): n = {len(seeds)} seeds × {'/'.join(map(str, scenes))} scenes "
            "per bar, 95% Wilson CI"
        )
        plot_success(report["table"], os.path.join(spec.out, "report.png"), title=title)
    return report

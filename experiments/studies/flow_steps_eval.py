"""Closed-loop success of trained policies against the number of Euler steps of the action flow.

    python -m experiments.studies.flow_steps_eval --steps 10,5,3,2,1 --runs RUN_DIR [RUN_DIR ...] \
        --out experiments/results/flow_steps_<name>.json

Fewer flow steps is the chunk's latency lever at pi05 size (each action-expert step is ~1.5 ms of the
chunk on an H100, docs/RUNTIME.md), so this asks what it costs in closed loop. Every run directory is a
finished training run; each step count is evaluated with `--stages=eval --eval.num_flow_steps=N --resume`
on the run's own config (same evaluation seeds, same checkpoint: the final one), into
`eval_flow<N>/` (the default count's results are the run's `eval/`). Evaluations already there are
reused, so an interrupted sweep continues. The JSON has the successes per run, task and condition, the
totals per step count and a two-sided Fisher exact test of each count against the default.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from unitac_jax.evaluation.stats import fisher_exact_two_sided, wilson_interval


def evaluate(run_dir: str, steps: int) -> list[dict]:
    from unitac_jax import config as config_lib
    from unitac_jax.pipeline.run import run_pipeline
    from unitac_jax.training.config import TrainConfig

    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = config_lib.from_dict(TrainConfig, json.load(f))
    if os.path.abspath(cfg.run_dir) != os.path.abspath(run_dir):
        raise SystemExit(
            f"{run_dir}/config.json says run_dir={cfg.run_dir!r}: the run was moved; evaluate it where "
            "it was trained, or edit run_dir in its config.json"
        )
    cfg = config_lib.apply_overrides(
        cfg, ["--stages=eval", "--eval.stage=final", f"--eval.num_flow_steps={steps}", "--progress=false"]
    )
    t0 = time.time()
    result = run_pipeline(cfg, resume=True)["eval"]  # skipped if this count was evaluated before
    print(f"{run_dir}: {steps} flow steps: {result['results']} ({time.time() - t0:.0f} s)", flush=True)
    with open(result["results"]) as f:
        return json.load(f)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--steps", default="10,5,3,2,1", help="comma-separated Euler step counts; the first is the baseline"
    )
    ap.add_argument("--runs", nargs="+", required=True, help="finished run directories")
    ap.add_argument("--out", default=None)
    ap.add_argument(
        "--plot",
        default=None,
        help="PNG: success against flow steps (Wilson 95%% intervals), and the "
        "chunk latency of the --latency bench_runtime JSONs beside it",
    )
    ap.add_argument(
        "--latency",
        nargs="*",
        default=[],
        help="bench_runtime JSONs (their manifest's num_flow_steps, chunk p50/p99) for the plot's second panel",
    )
    args = ap.parse_args(argv)
    counts = [int(s) for s in args.steps.split(",")]
    rows, totals = [], {}
    for n in counts:
        for run in args.runs:
            for r in evaluate(os.path.abspath(run), n):
                rows.append(
                    {
                        "run": run,
                        "flow_steps": n,
                        "task": r["task"],
                        "condition": r["condition"],
                        "successes": r["successes"],
                        "episodes": r["episodes"],
                        "median_min_target_distance_mm": r.get("median_min_target_distance_mm"),
                        "median_final_target_distance_mm": r.get("median_final_target_distance_mm"),
                    }
                )
                t = totals.setdefault(f"{n}|{r['task']}|{r['condition']}", {"successes": 0, "episodes": 0})
                t["successes"] += r["successes"]
                t["episodes"] += r["episodes"]
    base = counts[0]
    tests = {}
    for key, t in totals.items():
        n, task, cond = key.split("|")
        if int(n) == base:
            continue
        b = totals[f"{base}|{task}|{cond}"]
        tests[key] = {
            "vs_flow_steps": base,
            "p_fisher": fisher_exact_two_sided(t["successes"], t["episodes"], b["successes"], b["episodes"]),
        }
    pooled = {}
    for n in counts:
        s = sum(t["successes"] for k, t in totals.items() if k.startswith(f"{n}|"))
        e = sum(t["episodes"] for k, t in totals.items() if k.startswith(f"{n}|"))
        pooled[str(n)] = {"successes": s, "episodes": e}
    for n in counts[1:]:
        a, b = pooled[str(n)], pooled[str(base)]
        pooled[str(n)]["p_fisher_vs_baseline"] = fisher_exact_two_sided(
            a["successes"], a["episodes"], b["successes"], b["episodes"]
        )
    out = {"steps": counts, "runs": args.runs, "rows": rows, "totals": totals, "tests": tests, "pooled": pooled}
    for key, t in totals.items():
        p = tests.get(key, {}).get("p_fisher")
        print(f"{key:32s} {t['successes']:4d}/{t['episodes']:<4d}" + ("" if p is None else f"  p = {p:.3f} vs {base}"))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    if args.plot:
        plot(out, args.latency, args.plot)
    return out


def plot(out: dict, latency_files: list[str], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = 2 if latency_files else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.5 * panels, 4), squeeze=False)
    ax = axes[0][0]
    keys = sorted({k.split("|", 1)[1] for k in out["totals"]})
    for j, key in enumerate(keys):
        xs, ys, lo, hi = [], [], [], []
        for n in out["steps"]:
            t = out["totals"][f"{n}|{key}"]
            a, b = wilson_interval(t["successes"], t["episodes"])
            r = t["successes"] / t["episodes"]
            xs.append(n + 0.08 * (j - (len(keys) - 1) / 2))
            ys.append(100 * r)
            lo.append(100 * (r - a))
            hi.append(100 * (b - r))
        ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=key.replace("|", ", "))
    ax.set_xlabel("Euler steps of the action flow")
    ax.set_ylabel("closed-loop success (%)")
    ax.set_xticks(out["steps"])
    ax.set_title(f"success vs flow steps ({len(out['runs'])} runs)")
    ax.legend(fontsize=8)
    if latency_files:
        ax = axes[0][1]
        pts = []
        for f in latency_files:
            with open(f) as fh:
                d = json.load(fh)
            pts.append(
                (
                    d.get("inference", {}).get("num_flow_steps"),
                    d["chunk_fn"]["p50_ms"],
                    d["chunk_fn"]["p99_ms"],
                    d["device"],
                )
            )
        pts = sorted(p for p in pts if p[0] is not None)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label="chunk p50")
        ax.plot([p[0] for p in pts], [p[2] for p in pts], "s--", label="chunk p99")
        ax.axhline(20, color="grey", lw=0.8, ls=":", label="goal (p99 20 ms)")
        ax.set_xlabel("Euler steps of the action flow")
        ax.set_ylabel("exported chunk latency, batch 1 (ms)")
        ax.set_xticks(out["steps"])
        ax.set_title(f"pi05 chunk, {pts[0][3] if pts else ''}"[:60])
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

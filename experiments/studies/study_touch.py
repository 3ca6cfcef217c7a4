"""Does touch matter? The full UniTacVLA model against the vision-only π0.5 baseline, trained on the same
synthesised demonstrations and evaluated closed loop on the same seeds, clean and perturbed.

    python -m experiments.studies.study_touch --config sim-small --variants unitac,vision_only \
        --out experiments/results/study_touch/study_touch_h100 [--field=value ...]

Each variant is one `python -m unitac_jax.train` run (its own run dir under --runs); they run concurrently
as subprocesses on the same device (each gets 1/len(variants) of the GPU memory), since most of a run's wall
time is single-threaded XLA compilation. The runs share one synthesis of the demonstrations through the
dataset cache (--data-cache, docs/TRAINING.md): the first synthesises, the others wait for it and train on
the very same episodes. Extra --field=value arguments go to every run. The report (JSON + markdown) holds
per variant: the wall time of each stage, the last logged losses, and the success table; plus the device.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _last_metrics(run_dir: str, stage: str) -> dict:
    path = os.path.join(run_dir, f"metrics_{stage}.jsonl")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    if not lines:
        return {}
    row = json.loads(lines[-1])
    return {k: v for k, v in row.items() if "loss" in k or k.startswith("l_") or k == "steps_per_s" or k == "step"}


def _collect(run_dir: str) -> dict:
    out = {"stages": {}, "losses": {}}
    for stage in ("synth", "vmae", "stage1", "stage2", "eval", "export"):
        p = os.path.join(run_dir, "stages", f"{stage}.json")
        if os.path.exists(p):
            with open(p) as f:
                s = json.load(f)
            out["stages"][stage] = {"wall_s": s.get("wall_s"), **({"synth": s["tasks"]} if stage == "synth" else {})}
        m = _last_metrics(run_dir, stage)
        if m:
            out["losses"][stage] = m
    p = os.path.join(run_dir, "eval", "eval.json")
    if os.path.exists(p):
        with open(p) as f:
            out["eval"] = json.load(f)
    p = os.path.join(run_dir, "eval_stage1", "eval.json")  # --eval-stage1: the backbone without its controller
    if os.path.exists(p):
        with open(p) as f:
            out["eval_stage1"] = json.load(f)
    return out


def _tail(path: str, n: int = 6) -> list[str]:
    with open(path, errors="replace") as f:
        return [ln.rstrip("\n") for ln in f.readlines()[-n:]]


def _eval_stage1(args, procs, rc, env, extra, t0) -> None:
    """After the runs: `--stages=eval --eval.stage=stage1 --resume` in every finished run with a stage 2,
    concurrently, inside what is left of --timeout. A failure is reported, not fatal to the study."""
    evals = {}
    for v, (_, log, run_dir) in procs.items():
        if rc[v] != 0 or not os.path.isdir(os.path.join(run_dir, "checkpoints", "stage2")):
            continue
        cmd = [
            sys.executable,
            "-m",
            "unitac_jax.train",
            "--config",
            args.config,
            f"--model.variant={v}",
            f"--run_dir={run_dir}",
            "--stages=eval",
            "--progress=false",
            *extra,
            "--eval.stage=stage1",
            "--resume",
        ]
        elog = open(os.path.join(args.runs, f"{v}_eval_stage1.log"), "a")
        print(f"[study] {v} stage-1 evaluation: {' '.join(cmd)}  (log {elog.name})", flush=True)
        evals[v] = (subprocess.Popen(cmd, cwd=REPO, env=env, stdout=elog, stderr=subprocess.STDOUT), elog)
    for v, (p, elog) in evals.items():
        try:
            remaining = None if args.timeout is None else max(1.0, args.timeout - (time.time() - t0))
            code = p.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            p.terminate()
            code = p.wait()
        elog.close()
        if code != 0:
            print(f"[study] {v}: the stage-1 evaluation failed (rc {code}); see {elog.name}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="sim-small")
    ap.add_argument("--variants", default="unitac,vision_only")
    ap.add_argument("--runs", default="runs/study_touch", help="parent of the per-variant run dirs")
    ap.add_argument(
        "--out", default="experiments/results/study_touch/study_touch", help="report path stem (.json, .md, .png)"
    )
    ap.add_argument("--stages", default="synth,vmae,stage1,stage2,eval")
    ap.add_argument(
        "--data-cache",
        default="runs/data_cache",
        help="--data.cache_dir of every run: the variants share one synthesis per data config (empty: off)",
    )
    ap.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="seconds before the runs are stopped (SIGTERM: they checkpoint and can be resumed with --resume)",
    )
    ap.add_argument(
        "--eval-stage1",
        action="store_true",
        help="also evaluate the stage-1 checkpoint of every variant that has a stage 2 (the backbone "
        "with the controller's residual at exactly 0), into <run>/eval_stage1, on the same seeds",
    )
    args, extra = ap.parse_known_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / len(variants):.2f}", PYTHONUNBUFFERED="1")
    procs = {}
    t0 = time.time()
    os.makedirs(args.runs, exist_ok=True)
    for v in variants:
        run_dir = os.path.join(args.runs, v)
        cmd = [
            sys.executable,
            "-m",
            "unitac_jax.train",
            "--config",
            args.config,
            f"--model.variant={v}",
            f"--run_dir={run_dir}",
            f"--stages={args.stages}",
            "--progress=false",
            *([f"--data.cache_dir={args.data_cache}"] if args.data_cache else []),
            *extra,
        ]
        if os.path.exists(os.path.join(run_dir, "config.json")):
            cmd.append("--resume")
        log = open(os.path.join(args.runs, f"{v}.log"), "a")
        print(f"[study] {v}: {' '.join(cmd)}  (log {log.name})", flush=True)
        procs[v] = (subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT), log, run_dir)
    rc = {}
    for v, (p, log, _) in procs.items():
        try:
            remaining = None if args.timeout is None else max(1.0, args.timeout - (time.time() - t0))
            rc[v] = p.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            p.terminate()
            rc[v] = p.wait()
            print(f"[study] {v}: stopped after the {args.timeout} s timeout (resume by running this again)")
        log.close()
    if args.eval_stage1:
        _eval_stage1(args, procs, rc, env, extra, t0)
    import jax

    dev = jax.devices()[0]
    report = {
        "config": args.config,
        "extra_overrides": extra,
        "device": {"platform": dev.platform, "kind": dev.device_kind},
        "wall_s": time.time() - t0,
        "return_codes": rc,
        # A run that failed may leave an eval/ from an earlier run in the same dir: only a run that finished
        # (rc 0: it ran, or resumed under the same config, to the end) has results of this study.
        "variants": {
            v: _collect(run_dir) if rc[v] == 0 else {"stages": {}, "losses": {}, "failed": _tail(log.name)}
            for v, (_, log, run_dir) in procs.items()
        },
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out + ".json", "w") as f:
        json.dump(report, f, indent=2)
    from unitac_jax.evaluation.closed_loop import success_table

    rows = [r for v in report["variants"].values() for r in v.get("eval", []) + v.get("eval_stage1", [])]
    if rows:
        from unitac_jax.evaluation.plots import plot_success

        plot_success(rows, args.out + ".png", title=f"touch study: {args.config} on {dev.device_kind}")
    lines = [
        f"# Touch study: {args.config} on {dev.device_kind}",
        "",
        f"Variants {', '.join(variants)}; overrides {' '.join(extra) or '(none)'}; total wall {report['wall_s']:.0f} s.",
        "",
        success_table(rows) if rows else "(no evaluation finished)",
        "",
    ]
    for v, r in report["variants"].items():
        if "failed" in r:
            lines.append(
                f"- **{v}** (rc {rc[v]}): failed, no results; the end of its log:\n\n"
                + "\n".join("      " + ln for ln in r["failed"])
                + "\n"
            )
            continue
        walls = ", ".join(f"{k} {s['wall_s']:.0f} s" for k, s in r["stages"].items() if s.get("wall_s") is not None)
        lines.append(
            f"- **{v}** (rc {rc[v]}): {walls}; last losses: "
            + "; ".join(
                f"{k}: " + ", ".join(f"{n}={x:.4g}" for n, x in m.items() if n not in ("step",))
                for k, m in r["losses"].items()
            )
        )
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0 if all(c == 0 for c in rc.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

"""DAgger's per-round curves over training seeds: one pipeline run per seed with the dagger stage, and the
success of the pre-DAgger backbone (stage 1) beside the final one, on the same evaluation scenes.

    python -m experiments.studies.dagger_rounds --config sim-small --seeds 0,1,2 \
        --out experiments/results/dagger_rounds/sim_small_h100 [--field=value ...]

Each seed is one `python -m unitac_jax.train` run in <out>/runs/seed<s> with
`--stages=synth,vmae,stage1,dagger,stage2,eval` and then `--stages=eval --eval.stage=stage1` on the same run;
both are resumed when their run dir exists, so a killed study restarts where it stopped (the pipeline resumes
per stage and the dagger stage per round). Extra --field=value arguments go to every run (e.g.
--dagger.rounds=4 --dagger.episodes=64). The report, <out>/results.json and results.md, holds per seed every
round's rollout success, expert share and final fine-tune loss, and the two evaluations.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _read(path: str):
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def _train(run_dir: str, config: str, seed: int, args: list[str], log) -> int:
    cmd = [sys.executable, "-m", "unitac_jax.train", "--config", config, f"--run_dir={run_dir}", f"--seed={seed}"]
    if os.path.exists(os.path.join(run_dir, "config.json")):
        cmd.append("--resume")
    cmd += args
    print("[dagger_rounds] " + " ".join(cmd), flush=True)
    return subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)


def collect(run_dir: str) -> dict:
    """One seed's rounds and evaluations from its run dir."""
    dagger = _read(os.path.join(run_dir, "stages", "dagger.json")) or {}
    rounds = [
        {
            "round": r["round"],
            "beta": r["beta"],
            "fine_tune_final_loss": r["fine_tune"]["final_loss"],
            **{f"{task}/{k}": v for task, s in r["rollouts"].items() for k, v in s.items()},
        }
        for r in dagger.get("rounds", [])
    ]
    evals = {}
    for name in ("eval", "eval_stage1"):
        rows = _read(os.path.join(run_dir, name, "eval.json"))
        if rows:
            evals[name] = [
                {k: r[k] for k in ("policy", "task", "condition", "successes", "episodes", "ci95_low", "ci95_high")}
                for r in rows
            ]
    return {"rounds": rounds, "evals": evals, "plot": os.path.join(run_dir, "dagger_rounds.png")}


def markdown(report: dict) -> str:
    lines = [
        "| seed | round | beta | task | success | student alone | expert chunks | fine-tune loss |",
        "|---" * 8 + "|",
    ]
    for seed, res in report["seeds"].items():
        for r in res["rounds"]:
            tasks = sorted({k.split("/")[0] for k in r if "/" in k})
            for t in tasks:
                alone = r.get(f"{t}/student_only_success")
                lines.append(
                    f"| {seed} | {r['round']} | {r['beta']:.3f} | {t} | {100 * r[f'{t}/success']:.0f}% | "
                    f"{'-' if alone is None else f'{100 * alone:.0f}%'} | {100 * r[f'{t}/expert_chunk_share']:.0f}% | "
                    f"{r['fine_tune_final_loss']:.4f} |"
                )
    lines += ["", "| seed | checkpoint | task | condition | success | 95% CI |", "|---" * 6 + "|"]
    for seed, res in report["seeds"].items():
        for name, rows in res["evals"].items():
            for r in rows:
                lines.append(
                    f"| {seed} | {r['policy']} | {r['task']} | {r['condition']} | {r['successes']}/{r['episodes']} | "
                    f"{100 * r['ci95_low']:.0f}–{100 * r['ci95_high']:.0f}% |"
                )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="sim-small")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--out", required=True)
    args, extra = ap.parse_known_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    os.makedirs(os.path.join(args.out, "runs"), exist_ok=True)
    report = {"config": args.config, "extra": extra, "seeds": {}}
    for seed in seeds:
        run_dir = os.path.join(args.out, "runs", f"seed{seed}")
        t0 = time.perf_counter()
        with open(os.path.join(args.out, f"seed{seed}.log"), "a") as log:
            rc = _train(run_dir, args.config, seed, ["--stages=synth,vmae,stage1,dagger,stage2,eval", *extra], log)
            if rc == 0:
                rc = _train(run_dir, args.config, seed, ["--stages=eval", "--eval.stage=stage1", *extra], log)
        report["seeds"][str(seed)] = dict(collect(run_dir), rc=rc, wall_s=time.perf_counter() - t0)
        print(f"[dagger_rounds] seed {seed}: rc {rc}, {time.perf_counter() - t0:.0f}s", flush=True)
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(report, f, indent=2)
        with open(os.path.join(args.out, "results.md"), "w") as f:
            f.write(markdown(report))
    return 0 if all(s["rc"] == 0 for s in report["seeds"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())

"""End-to-end training throughput: env steps/s and policy decisions/s of `mopa_sac` and `sac`.

`python -m benchmarks.train_throughput [--task push2d] [--algo mopa_sac] [--steps N] [--num-envs N]`
runs the real trainer (`mopa_jax.training.train.Trainer`) for a fixed env-step budget at the paper's settings
and reports the figures of the second half of the run (the first half holds the jit compiles and the
random warm-up), with the host-time split into deciding, waiting for the planner, env stepping and
updates (the trainer's `--profile` timing, which blocks after each phase).
"""

from __future__ import annotations

import argparse
import csv
import tempfile
from pathlib import Path

from mopa_jax.training import run_dir, train
from mopa_jax.training.train_config import resolve_config


def run(task: str = "push2d", algo: str = "mopa_sac", steps: int = 100_000, num_envs: int = 256,
        planner_workers: int = 0, extra: list[str] | None = None, windows: int = 2) -> dict:
    """Train for `steps` env steps; figures of the last of `windows` equal windows (with the default 2, the
    second half: the compile and the warm-up excluded; 1 = the whole run, one evaluation, for smoke tests)."""
    with tempfile.TemporaryDirectory() as tmp:
        log_dir = Path(tmp) / "run"
        argv = ["--env", task, "--algo", algo, "--total-steps", str(steps), "--num-envs", str(num_envs),
                "--eval-interval", str(max(steps // windows, 1)), "--eval-episodes", str(min(num_envs, 32)),
                "--ckpt-interval", str(10 * steps), "--planner-workers", str(planner_workers),
                "--profile", "--no-progress", "--log-dir", str(log_dir)] + list(extra or [])
        config = run_dir.prepare_log_dir(resolve_config(argv))
        trainer = train.Trainer(config)
        try:
            trainer.run()
        finally:
            trainer.close()
        rows = list(csv.DictReader((log_dir / "metrics.csv").open()))
    last = rows[-1]
    keys = ("env_steps", "steps_per_s", "decisions_per_s", "transitions", "updates", "time_decide",
            "time_planner_wait", "time_env_step", "time_update", "success_rate", "plans")
    return {"task": task, "algo": algo, "num_envs": num_envs, **{k: float(last[k]) for k in keys}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push2d")
    parser.add_argument("--algo", default="mopa_sac", choices=("mopa_sac", "sac"))
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--planner-workers", type=int, default=0)
    args, extra = parser.parse_known_args(argv)
    res = run(args.task, args.algo, args.steps, args.num_envs, args.planner_workers, extra)
    print(" ".join(f"{k}={v}" for k, v in res.items()))


if __name__ == "__main__":
    main()

"""Run the benchmarks and write `benchmarks/results/<date>-<device>.json`.

`python -m benchmarks.run [--quick] [--only NAME ...] [--tasks ...]` runs, on whatever device JAX sees:
`env_step` (batched env steps/s of the lean model and any `--physics` variants), `cpu_peer` (CPU MuJoCo,
one process per core, same MJCF and env step: the alternative to beat), `planner` (collision checks/s, plans/s of the
pool), `sac_update`
(updates/s, single vs scan), `train` (end-to-end env steps/s of mopa_sac and sac) and `reference`
(the original unbatched design rebuilt from our parts), prints a summary and saves every figure
with its spread over repeats. `--quick` uses tiny sizes (for the test suite).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

RESULTS_DIR = Path(__file__).parent / "results"


def _env_step(tasks: list[str], quick: bool, opts: argparse.Namespace) -> dict:
    from benchmarks import env_throughput

    sizes = [4] if quick else opts.batch_sizes
    physics = [env_throughput.parse_physics(p) for p in opts.physics]
    # --quick times the env tests' physics program (push2d, batch 4: tests/envs/conftest.py), which the test suite
    # compiles anyway (every horizon steps the same program: the time limit is data).
    return env_throughput.run(tasks=tasks, batch_sizes=sizes, steps=2 if quick else opts.env_steps,
                              repeats=1 if quick else 3, physics=physics, on_result=opts.save_partial)


def _cpu_peer(tasks: list[str], quick: bool, opts: argparse.Namespace) -> dict:
    from benchmarks import cpu_peer, env_throughput

    physics = [env_throughput.parse_physics(p) for p in opts.peer_physics]
    return cpu_peer.run(tasks, physics=physics[:1] if quick else physics, procs=1 if quick else opts.peer_procs,
                        seconds=1.0 if quick else opts.peer_seconds)


def _planner(tasks: list[str], quick: bool, opts: argparse.Namespace) -> dict:
    from benchmarks import planner_throughput

    return {t: planner_throughput.run(task=t, quick=quick) for t in tasks}


def _sac_update(tasks: list[str], quick: bool, opts: argparse.Namespace) -> dict:
    from benchmarks import sac_update

    return sac_update.run(task=tasks[-1], scan_length=8 if quick else 64, repeats=2 if quick else 5,
                          calls=2 if quick else 20)


def _train(tasks: list[str], quick: bool, opts: argparse.Namespace) -> dict:
    from benchmarks import train_throughput

    out = {}
    for task in tasks:
        for algo in opts.algos:
            if quick:  # TINY's sizes (tests/training/tiny.py) on push2d: the physics step is the env tests' program,
                # the trainer's own programs compile here; one window, and a warm-up of 60 transitions so that the
                # 120 env steps reach an update chunk
                out[f"{task}/{algo}"] = train_throughput.run(
                    task, algo, steps=120, num_envs=4, planner_workers=1, windows=1,
                    extra=["--horizon", "60", "--start-steps", "60", "--update-chunk", "32", "--batch-size", "64",
                           "--replay-capacity", "20000", "--eval-episodes", "4"])
            else:
                out[f"{task}/{algo}"] = train_throughput.run(task, algo, steps=opts.train_steps,
                                                             num_envs=opts.train_envs)
    return out


def _reference(tasks: list[str], quick: bool, opts: argparse.Namespace) -> dict:
    from benchmarks import reference

    return {t: reference.run(task=t, seconds=1.0 if quick else opts.reference_seconds) for t in tasks}


BENCHMARKS: dict[str, Callable[[list[str], bool, argparse.Namespace], dict]] = {
    "env_step": _env_step, "cpu_peer": _cpu_peer, "planner": _planner, "sac_update": _sac_update, "train": _train,
    "reference": _reference,
}


def _versions() -> dict:
    import jax
    import mujoco

    try:
        from importlib.metadata import version

        ompl_version = version("ompl")
    except Exception:  # noqa: BLE001 - report, don't fail
        ompl_version = "unknown"
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except OSError:
        commit = "unknown"
    dev = jax.devices()[0]
    return {"device": getattr(dev, "device_kind", str(dev)), "platform": dev.platform, "jax": jax.__version__,
            "mujoco": mujoco.__version__, "ompl": ompl_version, "python": platform.python_version(),
            "commit": commit}


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes, for tests")
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), help="run only these benchmarks")
    parser.add_argument("--tasks", nargs="+", default=None, help="tasks (default: all four; push2d with --quick)")
    parser.add_argument("--out-dir", default=str(RESULTS_DIR))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 64, 512, 4096], help="env_step batch sizes")
    parser.add_argument("--env-steps", type=int, default=20, help="timed calls per repeat of env_step")
    parser.add_argument("--physics", nargs="+", default=["lean"],
                        help="env_step models: lean, full or k=v,k=v LeanPhysics overrides (benchmarks.env_throughput)")
    parser.add_argument("--peer-physics", nargs="+", default=["lean", "full"], help="cpu_peer models")
    parser.add_argument("--peer-procs", type=int, default=None, help="cpu_peer processes (default: every core)")
    parser.add_argument("--peer-seconds", type=float, default=5.0, help="timed seconds per cpu_peer model")
    parser.add_argument("--train-steps", type=int, default=100_000, help="env steps per train benchmark run")
    parser.add_argument("--train-envs", type=int, default=512, help="envs per train benchmark run")
    parser.add_argument("--algos", nargs="+", default=["mopa_sac", "sac"], help="algos of the train benchmark")
    parser.add_argument("--reference-seconds", type=float, default=30.0, help="timed seconds of the reference")
    args = parser.parse_args(argv)
    tasks = args.tasks or (["push2d"] if args.quick else ["push2d", "sawyer_push", "sawyer_lift", "sawyer_assembly"])
    info = _versions()
    record = {"date": datetime.date.today().isoformat(), **info, "quick": args.quick, "tasks": tasks,
              "argv": sys.argv[1:] if argv is None else argv, "results": {}}
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = str(info["device"]).replace(" ", "_").replace("/", "_")
    path = out_dir / f"{record['date']}-{device}{'-quick' if args.quick else ''}.json"
    for name in args.only or list(BENCHMARKS):
        t0 = time.perf_counter()
        print(f"== {name}", flush=True)

        def save_partial(partial: dict, name: str = name) -> None:
            record["results"][name] = partial
            path.write_text(json.dumps(record, indent=2, default=str))

        args.save_partial = save_partial
        record["results"][name] = BENCHMARKS[name](tasks, args.quick, args)
        record["results"][name + "_wall_s"] = round(time.perf_counter() - t0, 1)
        print(json.dumps(record["results"][name], indent=1, default=str)[:4000], flush=True)
        path.write_text(json.dumps(record, indent=2, default=str))  # after each one: a cut-off run keeps the rest
    print(path)
    return path


if __name__ == "__main__":
    main()

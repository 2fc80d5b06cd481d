"""Planner throughput on realistic MoPA queries: collision checks/s, plan time per status, pool plans/s.

`python -m benchmarks.planner_throughput [--task push2d] [--quick] [--workers 1 2 16] [--stream 2000]
[--sweep] [--out FILE.json]` prints a table (and writes the JSON); `run()` returns the same figures as a
dict for `benchmarks.run`. (The A/B against the planner as it was before issue 19 is recorded in
benchmarks/RESULTS.md; that old copy of the planner is no longer kept.)

Queries follow the MoPA action interface (paper Sec. 3.2-3.3 and Eq. 1): the start is a state
of the task's reset distribution (the CPU twin's qpos0 with the task's initial arm pose, the arm
joints perturbed by U(-0.02, 0.02), 2D Push's box and target drawn in their reset region), the goal
is start + a with a ~ U(-dq_mp, dq_mp) per joint, kept only if max|a| > dq_step (a planner action).
Invalid starts are redrawn. In-process query i is planned with seed `request_seed(seed, i)`. The pool is
timed on a steady stream (`--stream` queries submitted at once, so every worker always has work queued,
as in training) and on the old 100-query batch (submitted at once, then waited for); the in-process
straight-line figure is the best of 3 runs (1 with --quick): the CPU is shared, and the fastest run is the one
least disturbed. Collision checking stays on the
CPU: batched MJX collision runs at ~20 checks/s on a CPU against ~1e5/s here, so device-side straight-line
checks are out of scope.

The env (and so JAX) is imported inside `run` only: the pool's 'spawn' workers re-import this module.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def _base_qpos(env, rng: np.random.Generator) -> np.ndarray:
    """The task's start layout drawn with `rng` (`Env.cpu_reset_qpos`), before the arm noise."""
    return env.cpu_reset_qpos(rng)


def make_queries(env, spec, num: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """`num` MoPA planner queries: starts (num, nq) from the reset distribution, goals (num, dof)."""
    from mopa_jax.planner import CollisionChecker

    rng = np.random.default_rng(seed)
    checker = CollisionChecker(spec)
    ids = np.asarray(spec.robot_qpos_ids)
    dq_mp, dq_step = env.preset.dq_mp, spec.dq_step
    starts, goals = [], []
    while len(starts) < num:
        qpos = _base_qpos(env, rng)
        qpos[ids] += rng.uniform(-0.02, 0.02, len(ids))
        if not checker.is_valid(qpos):
            continue
        action = rng.uniform(-dq_mp, dq_mp, len(ids))
        if np.max(np.abs(action)) <= dq_step:
            continue
        starts.append(qpos)
        goals.append(qpos[ids] + action)
    return np.stack(starts), np.stack(goals)


def _checks_per_second(checker_cls, spec, starts, goals, num: int, seed: int) -> tuple[float, float]:
    """Raw `is_valid_robot` rate on states drawn along the query lines (passive state set per row), and the
    valid fraction."""
    rng = np.random.default_rng(seed)
    checker = checker_cls(spec)
    ids = np.asarray(spec.robot_qpos_ids)
    rows = np.sort(rng.integers(len(starts), size=num))  # grouped by start, as the planner checks them
    ts = rng.uniform(0, 1, size=(num, 1))
    states = (starts[rows][:, ids] + ts * (goals[rows] - starts[rows][:, ids])).tolist()
    valid = 0
    t0 = time.perf_counter()
    last = -1
    for row, q in zip(rows, states):
        if row != last:
            checker.set_passive(starts[row])
            last = row
        valid += checker.is_valid_robot(q)
    return num / (time.perf_counter() - t0), valid / num


def _percentiles(values) -> dict:
    values = np.asarray(values) * 1e3
    return {"median_ms": float(np.median(values)), "p90_ms": float(np.percentile(values, 90))}


def _best_time(fn, repeats: int) -> float:
    """Fastest of `repeats` wall times of fn(): the figure least disturbed by other load on a shared CPU."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _plan_in_process(planner_cls, seed_fn, spec, starts, goals, seed: int, keep: bool = False) -> dict:
    """Plan every query in this process; per-status times, success rate, mean path length, RRT timings
    (and, with `keep`, the PlanResults under "_results")."""
    planner = planner_cls(spec, seed=seed)
    results = [planner.plan(q, g, seed=seed_fn(seed, i)) for i, (q, g) in enumerate(zip(starts, goals))]
    extra = {"_results": results} if keep else {}
    total = sum(r.plan_time for r in results)
    statuses = {}
    for status in ("direct", "interpolated", "planned", "goal_adjusted", "failed"):
        rs = [r for r in results if r.status.value == status]
        if rs:
            statuses[status] = {"count": len(rs), **_percentiles([r.plan_time for r in rs]),
                                "mean_steps": float(np.mean([r.num_steps for r in rs])),
                                "mean_checks": float(np.mean([r.num_checks for r in rs]))}
    ok = [r for r in results if r.success]
    rrt = [r for r in ok if r.solver_calls]
    return {
        "plans_per_s": len(results) / total, "planner_checks_per_s": sum(r.num_checks for r in results) / total,
        "rrt_fraction": float(np.mean([r.solver_calls for r in results])),
        "success_rate": len(ok) / len(results), "mean_steps": float(np.mean([r.num_steps for r in ok])),
        "statuses": statuses,
        "rrt": {"count": len(rrt), **({"solve_median_ms": float(np.median([r.solve_time for r in rrt]) * 1e3),
                                      "simplify_median_ms": float(np.median([r.simplify_time for r in rrt]) * 1e3),
                                      **_percentiles([r.plan_time for r in rrt])} if rrt else {})},
        **extra,
    }


SWEEP = ((0.1, 0.1), (0.2, 0.1), (0.3, 0.1), (0.5, 0.1), (0.1, 0.05), (0.3, 0.05))  # (range, simplify s)


def _sweep_settings(spec, starts, goals, results, seed: int) -> list[dict]:
    """RRT-Connect range and simplify budget on the queries that needed RRT (same seeds); the mean path length
    of the whole query set (the other queries never reach OMPL, so they keep their plans) vs today's setting."""
    from mopa_jax.planner import MotionPlanner, request_seed

    rrt = [i for i, r in enumerate(results) if r.solver_calls]
    fixed = [r.num_steps for r in results if r.success and not r.solver_calls]
    rows = []
    for planner_range, simplify_time in SWEEP:
        planner = MotionPlanner(dataclasses.replace(spec, planner_range=planner_range), simplify_time=simplify_time)
        rs = [planner.plan(starts[i], goals[i], seed=request_seed(seed, i)) for i in rrt]
        ok = [r for r in rs if r.success]
        steps = fixed + [r.num_steps for r in ok]
        rows.append({"planner_range": planner_range, "simplify_time_s": simplify_time, "rrt_queries": len(rs),
                     "rrt_success": len(ok), "rrt_mean_steps": float(np.mean([r.num_steps for r in ok])) if ok else 0.0,
                     "all_success_rate": (len(fixed) + len(ok)) / len(results), "all_mean_steps": float(np.mean(steps)),
                     "mean_checks": float(np.mean([r.num_checks for r in rs])),
                     **({"solve_median_ms": float(np.median([r.solve_time for r in ok]) * 1e3),
                         "simplify_median_ms": float(np.median([r.simplify_time for r in ok]) * 1e3),
                         **_percentiles([r.plan_time for r in ok])} if ok else {})})
    base = rows[0]
    for row in rows:
        row["all_mean_steps_rel"] = row["all_mean_steps"] / base["all_mean_steps"] - 1.0
    return rows


def _plan_batch(pool, starts, goals) -> list:
    """Plan query i with request id i (seed `request_seed(seed, i)`) on an idle `pool` and wait for all of them."""
    pool.submit(list(range(len(starts))), starts, goals)
    results = pool.collect(timeout=600)
    assert len(results) == len(starts), f"batch: {len(results)} of {len(starts)} answered"
    return [r for _, r in sorted(results, key=lambda pair: pair[0])]


def _time_pool(pool, starts, goals, batch_n: int) -> dict:
    """Plans/s of a ready pool on a steady stream (every query submitted at once) and on a `batch_n` batch."""
    _plan_batch(pool, starts[:pool.num_workers], goals[:pool.num_workers])  # warm every worker up (first OMPL call)
    t0 = time.perf_counter()
    pool.submit(list(range(len(starts))), starts, goals)
    results = pool.collect(timeout=600)
    stream_s = time.perf_counter() - t0
    assert len(results) == len(starts), f"stream: {len(results)} of {len(starts)} answered"
    t0 = time.perf_counter()
    _plan_batch(pool, starts[:batch_n], goals[:batch_n])
    batch_s = time.perf_counter() - t0
    ok = [r for _, r in results if r.success]
    return {"stream_plans_per_s": len(starts) / stream_s, "stream_queries": len(starts),
            "stream_success_rate": len(ok) / len(results),
            "stream_mean_steps": float(np.mean([r.num_steps for r in ok])),
            "batch_plans_per_s": batch_n / batch_s, "batch_queries": batch_n}


def _time_straight_lines(planner, starts, goals, repeats: int) -> dict:
    """The in-process straight-line check (`MotionPlanner.straight_line_free`) of every query: its time and the
    fraction of free lines."""
    free = [planner.straight_line_free(q, g) for q, g in zip(starts, goals)]
    inprocess = _best_time(lambda: [planner.straight_line_free(q, g) for q, g in zip(starts, goals)], repeats)
    return {"num_requests": len(starts), "free_fraction": float(np.mean(free)), "inprocess_ms": inprocess * 1e3}


def _measure(spec, starts, goals, stream_q, workers, seed: int, quick: bool, sweep: bool = False) -> dict:
    from mopa_jax.planner import CollisionChecker as checker_cls
    from mopa_jax.planner import MotionPlanner as planner_cls
    from mopa_jax.planner import PlannerPool as pool_cls
    from mopa_jax.planner import request_seed as seed_fn

    checks_per_s, valid_fraction = _checks_per_second(checker_cls, spec, starts, goals,
                                                      2_000 if quick else 20_000, seed)
    out = {"checks_per_s": checks_per_s, "valid_fraction": valid_fraction,
           **_plan_in_process(planner_cls, seed_fn, spec, starts, goals, seed, keep=True), "pool": {}}
    results = out.pop("_results")
    if sweep:
        out["sweep"] = _sweep_settings(spec, starts, goals, results, seed)
    batch_n = min(len(starts), 24 if quick else 100)
    line_n = 64 if quick else 256
    reps = -(-line_n // len(starts))
    lines = (np.tile(starts, (reps, 1))[:line_n], np.tile(goals, (reps, 1))[:line_n])
    out["straight_line"] = _time_straight_lines(planner_cls(spec), *lines, 1 if quick else 3)
    for w in workers:
        with pool_cls(spec, num_workers=w, seed=seed) as pool:
            pool.wait_ready(timeout=180)
            out["pool"][w] = _time_pool(pool, *stream_q, batch_n)
    return out


def run(task: str = "push2d", quick: bool = False, seed: int = 0, num_queries: int | None = None,
        workers: list[int] | None = None, stream: int | None = None, sweep: bool = False) -> dict:
    """Measure the planner on `task`; returns a dict of the figures printed by `main`.

    Args:
      task: registry name of the task.
      quick: small sizes (a smoke run of a few seconds on 2D Push, for CI).
      seed: seeds the queries and the planners.
      num_queries: in-process planner queries (default 24 quick, 200 full).
      workers: pool sizes to time (default 1, 2 and the CPU count; 2 with quick).
      stream: queries of the steady-stream pool measurement (default 2000; 32 with quick).
      sweep: re-plan the RRT queries with the `SWEEP` ranges and simplify budgets (key "new" / "sweep").
    """
    from mopa_jax.envs import make

    env = make(task)
    spec = env.planner_spec()
    n = num_queries or (24 if quick else 200)
    cores = os.cpu_count() or 1
    workers = sorted(set(workers or ([2] if quick else [1, 2, cores])))
    stream = stream or (32 if quick else 2000)
    starts, goals = make_queries(env, spec, max(n, stream), seed)
    stream_q = (starts[:stream], goals[:stream])
    starts, goals = starts[:n], goals[:n]
    from mopa_jax.planner import MotionPlanner

    probe = MotionPlanner(spec)
    out = {"task": task, "cpu_count": cores, "num_queries": n, "resolution_rad": spec.resolution,
           "time_limit_s": probe.time_limit, "simplify_time_s": probe.simplify_time,
           "planner_range": spec.planner_range,
           "workers": workers, "new": _measure(spec, starts, goals, stream_q, workers, seed, quick, sweep)}
    return out


def _print_one(name: str, m: dict) -> None:
    print(f"[{name}] collision checks/s: {m['checks_per_s']:,.0f} raw ({m['valid_fraction']:.0%} valid), "
          f"{m['planner_checks_per_s']:,.0f} inside plan calls; in-process {m['plans_per_s']:.1f} plans/s, "
          f"RRT for {m['rrt_fraction']:.0%}, success {m['success_rate']:.1%}, mean H {m['mean_steps']:.2f}")
    print(f"  {'status':<14}{'count':>7}{'median ms':>12}{'p90 ms':>10}{'mean H':>9}{'checks':>9}")
    for status, s in m["statuses"].items():
        print(f"  {status:<14}{s['count']:>7}{s['median_ms']:>12.2f}{s['p90_ms']:>10.1f}{s['mean_steps']:>9.1f}"
              f"{s['mean_checks']:>9.0f}")
    if m["rrt"]["count"]:
        r = m["rrt"]
        print(f"  RRT-Connect + simplify: median {r['median_ms']:.1f} ms (solve {r['solve_median_ms']:.1f}, "
              f"simplify {r['simplify_median_ms']:.1f}), p90 {r['p90_ms']:.1f} ms")
    print("  pool: " + "; ".join(f"{w} worker{'s' if w > 1 else ''}: stream {p['stream_plans_per_s']:.1f}/s, "
                                 f"{p['batch_queries']}-batch {p['batch_plans_per_s']:.1f}/s"
                                 for w, p in m["pool"].items()))
    for row in m.get("sweep", []):
        print(f"  range {row['planner_range']:g}, simplify {row['simplify_time_s']:g} s: RRT success "
              f"{row['rrt_success']}/{row['rrt_queries']}, RRT mean H {row['rrt_mean_steps']:.1f}, all-query mean H "
              f"{row['all_mean_steps']:.2f} ({row['all_mean_steps_rel']:+.1%}), "
              f"plan median {row.get('median_ms', 0):.1f} ms "
              f"(solve {row.get('solve_median_ms', 0):.1f}, simplify {row.get('simplify_median_ms', 0):.1f}), "
              f"{row['mean_checks']:.0f} checks")
    lines = m["straight_line"]
    print(f"  straight-line check of {lines['num_requests']} requests ({lines['free_fraction']:.0%} free): "
          f"in-process {lines['inprocess_ms']:.1f} ms")


def print_table(out: dict) -> None:
    """Print `run`'s figures as plain-text tables."""
    print(f"planner throughput: {out['task']}, {out['num_queries']} MoPA queries, {out['cpu_count']} CPU cores, "
          f"resolution {out['resolution_rad']:.3g} rad, range {out['planner_range']:g}, time limit "
          f"{out['time_limit_s']:g} s, simplify {out['simplify_time_s']:g} s")
    _print_one("new", out["new"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push2d")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-queries", type=int, default=None)
    parser.add_argument("--workers", type=int, nargs="+", default=None, help="pool sizes (default 1 2 CPU count)")
    parser.add_argument("--stream", type=int, default=None, help="queries of the steady-stream measurement")
    parser.add_argument("--sweep", action="store_true", help="re-plan the RRT queries with other ranges/budgets")
    parser.add_argument("--out", default=None, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    out = run(args.task, quick=args.quick, seed=args.seed, num_queries=args.num_queries, workers=args.workers,
              stream=args.stream, sweep=args.sweep)
    print_table(out)
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"argv": sys.argv[1:] if argv is None else argv, **out}, indent=2, default=str))
        print(path)


if __name__ == "__main__":
    main()

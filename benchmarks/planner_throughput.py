"""Planner throughput on realistic MoPA queries: collision checks/s, plan time per status, pool plans/s.

`python -m benchmarks.planner_throughput [--task push2d] [--quick]` prints a table; `run()` returns the
same figures as a dict for `benchmarks.run`.

Queries follow the MoPA action interface (paper Sec. 3.2-3.3, TASKS.md section 2): the start is a state
of the task's reset distribution (the CPU twin's qpos0 with the task's initial arm pose, the arm
joints perturbed by U(-0.02, 0.02), 2D Push's box and target drawn in their reset region), the goal
is start + a with a ~ U(-dq_mp, dq_mp) per joint, kept only if max|a| > dq_step (a planner action).
Invalid starts are redrawn. Pool and straight-line figures are the best of 3 runs (1 with --quick):
the CPU is shared, and the fastest run is the one least disturbed. Collision checking stays on the CPU: batched MJX collision runs at ~20
checks/s on this CPU against ~1e5/s here (OMPL_MJX_NOTES.md), so device-side straight-line checks
are out of scope.

The env (and so JAX) is imported inside `run` only: the pool's 'spawn' workers re-import this module.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def _base_qpos(env, rng: np.random.Generator) -> np.ndarray:
    qpos = np.array(env.mj_model.qpos0, np.float64)
    init = getattr(env, "init_arm_qpos", None)
    if init is not None:
        qpos[np.asarray(env.robot_qpos_ids)] = np.asarray(init)
    if env.name == "push2d":
        from mopa_jax.envs import push2d

        while True:
            goal, box = rng.uniform(push2d.REGION_LOW, push2d.REGION_HIGH, (2, 2))
            if np.sqrt(np.sum((box - goal) ** 2) + 0.015 ** 2) > 0.1 and goal[0] <= box[0]:
                break
        qpos[list(env.target_qpos)] = goal
        qpos[list(env.box_qpos)] = box
    return qpos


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


def _checks_per_second(spec, starts, goals, num: int, seed: int) -> tuple[float, float]:
    """Raw `is_valid_robot` rate on states drawn along the query lines, and the valid fraction."""
    from mopa_jax.planner import CollisionChecker

    rng = np.random.default_rng(seed)
    checker = CollisionChecker(spec)
    ids = np.asarray(spec.robot_qpos_ids)
    rows = rng.integers(len(starts), size=num)
    ts = rng.uniform(0, 1, size=(num, 1))
    states = starts[rows][:, ids] + ts * (goals[rows] - starts[rows][:, ids])
    valid = 0
    t0 = time.perf_counter()
    last = -1
    for row, q in zip(rows, states):
        if row != last:
            checker.set_passive(starts[row])
            last = row
        valid += checker.is_valid_robot(q.tolist())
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


def _time_pool_plans(spec, starts, goals, workers: int, seed: int, repeats: int) -> float:
    from mopa_jax.planner import PlannerPool

    with PlannerPool(spec, num_workers=workers, seed=seed) as pool:
        pool.wait_ready(timeout=120)
        return len(starts) / _best_time(lambda: pool.plan_batch(starts, goals), repeats)


def _time_straight_lines(spec, starts, goals, workers: int, repeats: int) -> dict:
    from mopa_jax.planner import MotionPlanner, PlannerPool

    planner = MotionPlanner(spec)
    serial = [planner.straight_line_free(q, g) for q, g in zip(starts, goals)]
    inprocess = _best_time(lambda: [planner.straight_line_free(q, g) for q, g in zip(starts, goals)], repeats)
    with PlannerPool(spec, num_workers=workers) as pool:
        pool.wait_ready(timeout=120)
        free = pool.straight_line_batch(starts, goals)
        batch = _best_time(lambda: pool.straight_line_batch(starts, goals), repeats)
        one_by_one = _best_time(lambda: [pool.straight_line_batch(starts[i:i + 1], goals[i:i + 1])
                                         for i in range(len(starts))], repeats)
    assert free.tolist() == serial, "pool and in-process straight-line checks disagree"
    return {"num_requests": len(starts), "free_fraction": float(np.mean(serial)), "inprocess_ms": inprocess * 1e3,
            "pool_batch_ms": batch * 1e3, "pool_one_by_one_ms": one_by_one * 1e3, "workers": workers}


def run(task: str = "push2d", quick: bool = False, seed: int = 0, num_queries: int | None = None) -> dict:
    """Measure the planner on `task`; returns a dict of the figures printed by `main`.

    Args:
      task: registry name of the task.
      quick: fewer queries (a smoke run of ~1 minute on 2D Push).
      seed: seeds the queries and the planners.
      num_queries: in-process planner queries (default 40 quick, 200 full).
    """
    from mopa_jax.envs import make
    from mopa_jax.planner import MotionPlanner, PlanStatus

    env = make(task)
    spec = env.planner_spec()
    n = num_queries or (40 if quick else 200)
    starts, goals = make_queries(env, spec, n, seed)

    checks_per_s, valid_fraction = _checks_per_second(spec, starts, goals, 5_000 if quick else 50_000, seed)

    planner = MotionPlanner(spec, seed=seed)
    by_status: dict[str, list] = {s.value: [] for s in PlanStatus}
    rrt_used, total_checks, steps = [], 0, {s.value: [] for s in PlanStatus}
    t0 = time.perf_counter()
    for q, g in zip(starts, goals):
        result = planner.plan(q, g)
        by_status[result.status.value].append(result.plan_time)
        steps[result.status.value].append(result.num_steps)
        rrt_used.append(result.solver_calls)
        total_checks += result.num_checks
    inprocess_time = time.perf_counter() - t0
    statuses = {s: {"count": len(t), **(_percentiles(t) if t else {}),
                    "mean_steps": float(np.mean(steps[s])) if t else 0.0} for s, t in by_status.items()}

    cores = os.cpu_count() or 1
    pool_n = min(n, 24 if quick else 100)
    repeats = 1 if quick else 3
    pool_rates = {w: _time_pool_plans(spec, starts[:pool_n], goals[:pool_n], w, seed, repeats)
                  for w in sorted({1, 2, cores})}

    line_n = 256
    reps = -(-line_n // n)
    line_starts, line_goals = np.tile(starts, (reps, 1))[:line_n], np.tile(goals, (reps, 1))[:line_n]
    lines = _time_straight_lines(spec, line_starts, line_goals, cores, repeats)

    return {
        "task": task, "cpu_count": cores, "num_queries": n, "resolution_rad": spec.resolution,
        "time_limit_s": planner.time_limit, "simplify_time_s": planner.simplify_time,
        "checks_per_s": checks_per_s, "valid_fraction": valid_fraction,
        "planner_checks_per_s": total_checks / inprocess_time,
        "inprocess_plans_per_s": n / inprocess_time, "rrt_fraction": float(np.mean(rrt_used)),
        "statuses": statuses, "pool_plans_per_s": pool_rates, "pool_queries": pool_n, "timing_repeats": repeats,
        "straight_line_batch": lines,
    }


def print_table(out: dict) -> None:
    """Print `run`'s figures as plain-text tables."""
    print(f"planner throughput: {out['task']}, {out['num_queries']} MoPA queries, {out['cpu_count']} CPU cores, "
          f"resolution {out['resolution_rad']:.3g} rad, time limit {out['time_limit_s']:g} s, "
          f"simplify {out['simplify_time_s']:g} s")
    print(f"collision checks/s: {out['checks_per_s']:,.0f} raw ({out['valid_fraction']:.0%} of states on the query "
          f"lines valid); {out['planner_checks_per_s']:,.0f} inside plan calls (OMPL callback included)")
    print(f"in-process: {out['inprocess_plans_per_s']:.1f} plans/s, RRT used by {out['rrt_fraction']:.0%} of queries")
    print(f"{'status':<14}{'count':>7}{'median ms':>12}{'p90 ms':>10}{'mean H':>9}")
    for status, s in out["statuses"].items():
        if s["count"]:
            print(f"{status:<14}{s['count']:>7}{s['median_ms']:>12.1f}{s['p90_ms']:>10.1f}{s['mean_steps']:>9.1f}")
    print(f"pool ({out['pool_queries']} queries, best of {out['timing_repeats']}): " + ", ".join(
        f"{w} worker{'s' if w > 1 else ''} {r:.1f} plans/s" for w, r in out["pool_plans_per_s"].items()))
    lines = out["straight_line_batch"]
    print(f"straight-line check of {lines['num_requests']} requests ({lines['free_fraction']:.0%} free): "
          f"in-process {lines['inprocess_ms']:.1f} ms, pool batch ({lines['workers']} workers, one round trip) "
          f"{lines['pool_batch_ms']:.1f} ms, pool one request per round trip {lines['pool_one_by_one_ms']:.1f} ms")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push2d")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-queries", type=int, default=None)
    args = parser.parse_args(argv)
    print_table(run(args.task, quick=args.quick, seed=args.seed, num_queries=args.num_queries))


if __name__ == "__main__":
    main()

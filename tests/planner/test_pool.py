"""PlannerPool: same answers as the in-process planner, crash and hang recovery, no leftover processes."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import time

import numpy as np
import psutil
import pytest

from mopa_jax.planner import AttachedObject, MotionPlanner, PlannerPool, PlanStatus, request_seed

SEED = 5


def _children() -> list[psutil.Process]:
    # The 'spawn' start method also starts multiprocessing's resource tracker, which lives as long as we do.
    return [p for p in psutil.Process().children(recursive=True)
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE
            and not any("resource_tracker" in part for part in p.cmdline())]


def _plan_and_wait(pool, qpos, goals, timeout: float = 60):
    """Plan a batch on `pool` (no other request outstanding) and wait: the results in request order."""
    ids = [("wait", i) for i in range(len(qpos))]
    pool.submit(ids, qpos, goals)
    got = dict(pool.collect(timeout=timeout))
    assert sorted(got) == sorted(ids), f"{len(got)} of {len(ids)} answered in {timeout} s"
    return [got[i] for i in ids]


def _batch(push2d_qpos, push2d_queries):
    goals = np.stack([push2d_queries.free, push2d_queries.in_obstacle, np.array([0.05, -0.08, 0.02, 0.0]),
                      push2d_queries.planned, np.array([0.3, 0.0, 0.0, 0.0]), np.array([-0.3, 0.2, 0.2, 0.2])])
    qpos = np.repeat(push2d_qpos[None], len(goals), axis=0)
    qpos[5, :4] = push2d_queries.in_obstacle  # an invalid start
    return qpos, goals


@pytest.fixture(scope="module")
def pool(push2d_spec):
    # 5 s solves: the known planned query takes ~20k checks, too close to the 1 s default on a loaded machine.
    with PlannerPool(push2d_spec, num_workers=2, seed=SEED, time_limit=5.0) as p:
        p.wait_ready(timeout=60)
        yield p


def test_pool_matches_in_process_planner(pool, push2d_spec, push2d_qpos, push2d_queries):
    qpos, goals = _batch(push2d_qpos, push2d_queries)
    ids = np.arange(len(goals)) + 100
    pool.submit(ids, qpos, goals)
    t0 = time.monotonic()
    early = pool.collect(timeout=0)  # non-blocking: whatever is done (the planned request is not)
    assert time.monotonic() - t0 < 0.05 and len(early) < len(ids)
    got = dict(early + pool.collect(timeout=30))
    assert sorted(got) == ids.tolist()
    # A seeded solve is the same search whatever the time limit, as long as it finishes: a long limit keeps
    # this reference from timing out on a loaded machine while the pool's workers use the same cores.
    planner = MotionPlanner(push2d_spec, time_limit=10.0)
    for rid, q, g in zip(ids, qpos, goals):
        expected = planner.plan(q, g, seed=request_seed(SEED, int(rid)))
        result = got[int(rid)]
        assert result.status is expected.status, (rid, result.reason, expected.reason)
        np.testing.assert_allclose(result.goal, expected.goal)
        if expected.solver_calls == 0:  # deterministic without RRT
            np.testing.assert_allclose(result.path, expected.path)
    statuses = {r.status for r in got.values()}
    assert {PlanStatus.INTERPOLATED, PlanStatus.GOAL_ADJUSTED, PlanStatus.DIRECT, PlanStatus.PLANNED,
            PlanStatus.FAILED} <= statuses


def test_stream_of_requests_is_batched_and_answered_exactly(pool, push2d_spec, push2d_qpos, push2d_queries):
    """Many requests in flight at once (batched both ways): every one answered, each as in-process."""
    rng = np.random.default_rng(3)
    base = np.stack([push2d_queries.free, push2d_queries.in_obstacle, np.array([0.05, -0.08, 0.02, 0.0])])
    goals = base[rng.integers(len(base), size=60)] + rng.uniform(-0.02, 0.02, (60, 4))
    qpos = np.repeat(push2d_qpos[None], len(goals), axis=0)
    ids = [("stream", i) for i in range(len(goals))]
    pool.submit(ids[:30], qpos[:30], goals[:30])
    pool.submit(ids[30:], qpos[30:], goals[30:])  # a second batch while the first is in flight
    got = dict(pool.collect(timeout=60))
    assert sorted(got) == ids
    planner = MotionPlanner(push2d_spec)
    for rid, q, g in zip(ids, qpos, goals):
        expected = planner.plan(q, g)
        assert got[rid].status is expected.status and expected.solver_calls == 0, (rid, expected.reason)
        np.testing.assert_allclose(got[rid].path, expected.path)


def test_submit_forms_and_input_errors(pool, push2d_qpos, push2d_queries):
    pool.submit([("a", push2d_qpos, push2d_queries.free, False), ("b", push2d_qpos, np.zeros(4))])
    with pytest.raises(ValueError, match="outstanding"):
        pool.submit([("a", push2d_qpos, push2d_queries.free, False)])
    with pytest.raises(ValueError, match="goal"):
        pool.submit([("c", push2d_qpos, np.zeros(3), False)])
    with pytest.raises(ValueError, match="attach"):
        pool.submit([("d", push2d_qpos, np.zeros(4), True)])
    got = dict(pool.collect(timeout=30))
    assert got["a"].status is PlanStatus.INTERPOLATED and got["b"].status is PlanStatus.DIRECT
    results = _plan_and_wait(pool, push2d_qpos[None].repeat(2, 0), np.stack([push2d_queries.free, np.zeros(4)]))
    assert [r.status for r in results] == [PlanStatus.INTERPOLATED, PlanStatus.DIRECT]


def test_killed_worker_is_restarted_and_its_requests_answered(pool, push2d_qpos, push2d_queries):
    goals = np.stack([push2d_queries.planned + [0.0, 0.01 * i, 0.0, 0.0] for i in range(6)])
    qpos = np.repeat(push2d_qpos[None], len(goals), axis=0)
    restarts = pool.num_restarts
    pool.submit(np.arange(len(goals)) + 1000, qpos, goals)
    time.sleep(0.15)  # both workers are inside an RRT solve now
    victim = pool.worker_pids[0]
    os.kill(victim, signal.SIGKILL)
    got = dict(pool.collect(timeout=60))
    assert sorted(got) == list(range(1000, 1000 + len(goals)))
    for result in got.values():
        assert result.status in (PlanStatus.PLANNED, PlanStatus.FAILED)
        if result.status is PlanStatus.FAILED:
            assert "died" in result.reason or "no exact solution" in result.reason
    assert pool.num_restarts == restarts + 1 and victim not in pool.worker_pids
    assert not psutil.pid_exists(victim) or psutil.Process(victim).status() == psutil.STATUS_ZOMBIE
    after = _plan_and_wait(pool, qpos[:2], np.stack([push2d_queries.free, np.zeros(4)]))
    assert [r.status for r in after] == [PlanStatus.INTERPOLATED, PlanStatus.DIRECT]


def test_hung_request_hits_deadline_and_pool_recovers(rigid_arm_spec, push2d_qpos, push2d_queries):
    before = {p.pid for p in _children()}
    with PlannerPool(rigid_arm_spec, num_workers=1, time_limit=5.0, deadline=0.3) as pool:
        pool.wait_ready(timeout=60)
        first_pid = pool.worker_pids[0]
        t0 = time.monotonic()
        pool.submit([("hung", push2d_qpos, push2d_queries.enclosed, False)])  # a 5 s unsolvable query
        [(rid, result)] = pool.collect(timeout=30)
        assert time.monotonic() - t0 < 2.0
        assert rid == "hung" and result.status is PlanStatus.FAILED and "deadline" in result.reason
        assert result.path.shape == (1, 4)
        [ok] = _plan_and_wait(pool, push2d_qpos[None], np.zeros((1, 4)) + 0.01)
        assert ok.status is PlanStatus.DIRECT and pool.worker_pids[0] != first_pid
        workers = pool.worker_pids
    assert not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
                   for pid in workers + [first_pid])
    assert {p.pid for p in _children()} <= before


def test_close_leaves_no_child_process(push2d_spec, push2d_qpos):
    before = {p.pid for p in _children()}
    pool = PlannerPool(push2d_spec, num_workers=2)
    pids = pool.worker_pids
    pool.submit([(i, push2d_qpos, np.zeros(4)) for i in range(4)])  # closing with work outstanding
    pool.close()
    pool.close()  # idempotent
    assert not any(p.pid in pids for p in _children())
    assert {p.pid for p in _children()} <= before
    assert not [c for c in multiprocessing.active_children() if c.pid in pids]
    with pytest.raises(RuntimeError, match="closed"):
        pool.submit([(0, push2d_qpos, np.zeros(4))])


def test_bad_spec_or_options_fail_fast_and_startup_failure_raises(push2d_spec, push2d_qpos):
    bad = dataclasses.replace(push2d_spec, attached=AttachedObject("box", "fingertip"))  # box has no free joint
    with pytest.raises(ValueError, match="free joint"):
        PlannerPool(bad, num_workers=1)
    with pytest.raises(ValueError, match="rrt_connect"):
        PlannerPool(push2d_spec, num_workers=1, algorithm="prm")
    before = {p.pid for p in _children()}
    with PlannerPool(push2d_spec, num_workers=1, startup_timeout=0.01) as pool:
        with pytest.raises(RuntimeError, match="not ready"):
            pool.wait_ready(timeout=30)
        with pytest.raises(RuntimeError, match="not ready"):
            pool.submit([(0, push2d_qpos, np.zeros(4))])
    assert {p.pid for p in _children()} <= before


def test_worker_modules_do_not_import_jax():
    import subprocess
    import sys

    code = ("import sys, mopa_jax.planner.pool, mopa_jax.planner.planner; "
            "sys.exit(int('jax' in sys.modules or 'mujoco.mjx' in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], cwd=os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__))))).returncode == 0


def _jax_platforms_seen(queue) -> None:
    """In a child: what JAX was told to use (`jax.config.jax_platforms`, read from the environment at import)."""
    import jax

    queue.put((os.environ.get("JAX_PLATFORMS"), jax.config.jax_platforms, jax.devices()[0].platform))


def test_spawned_workers_keep_jax_on_the_cpu(push2d_spec, monkeypatch):
    """With JAX_PLATFORMS unset in the parent (a GPU machine: JAX would take the GPU), a pool worker starts with
    JAX_PLATFORMS=cpu in its environment (/proc), a child started the same way imports a JAX restricted to the CPU,
    and the parent's environment is left as it was."""
    from mopa_jax.cpu_children import cpu_only_children

    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    with PlannerPool(push2d_spec, num_workers=1) as p:
        p.wait_ready(timeout=60)
        assert [psutil.Process(pid).environ().get("JAX_PLATFORMS") for pid in p.worker_pids] == ["cpu"]
    assert "JAX_PLATFORMS" not in os.environ
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    with cpu_only_children():
        child = ctx.Process(target=_jax_platforms_seen, args=(queue,))
        child.start()
    assert queue.get(timeout=120) == ("cpu", "cpu", "cpu")
    child.join(30)
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")
    with cpu_only_children():
        assert os.environ["JAX_PLATFORMS"] == "cpu"
    assert os.environ["JAX_PLATFORMS"] == "cuda,cpu"


def test_iteration_limited_plans_are_the_same_in_every_process(push2d_spec, push2d_qpos, push2d_queries):
    """With `max_iterations` a request's answer depends on its id (seed) alone: the pool's two workers, asked twice in
    opposite orders, and a planner in this process give the identical path for every request, RRT ones included,
    under a time limit the planned query could not meet."""
    qpos, goals = _batch(push2d_qpos, push2d_queries)
    ids = np.arange(len(goals)) + 300
    with PlannerPool(push2d_spec, num_workers=2, seed=SEED, time_limit=1e-3, max_iterations=50_000) as p:
        p.submit(ids, qpos, goals)
        first = dict(p.collect(timeout=120))
        p.submit(ids[::-1], qpos[::-1], goals[::-1])
        again = dict(p.collect(timeout=120))
    planner = MotionPlanner(push2d_spec, time_limit=1e-3, max_iterations=50_000)
    for rid, q, g in zip(ids, qpos, goals):
        expected = planner.plan(q, g, seed=request_seed(SEED, int(rid)))
        for result in (first[int(rid)], again[int(rid)]):
            assert result.status is expected.status, (rid, result.reason, expected.reason)
            np.testing.assert_array_equal(result.path, expected.path)
    assert PlanStatus.PLANNED in {r.status for r in first.values()}  # an RRT solve, ~0.4 s: past the time limit

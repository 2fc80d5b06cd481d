"""The planner round trip (`training.planner_link`) with a fake pool: request ids, the stash, padding, counting."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mopa_jax.training.metrics import Counters
from mopa_jax.planner.planner import PlanResult, PlanStatus, failed_result
from mopa_jax.training.planner_link import EVAL_ID_OFFSET, Lane, PlannerLink, pack_plans

N, LENGTH, HORIZON, DOF = 4, 8, 60, 2


class FakePool:
    """`PlannerPool.submit` / `collect` on a queue the test fills: `finish(rid, result)` makes a result ready."""

    def __init__(self):
        self.submitted: list[tuple] = []
        self.ready: list[tuple] = []
        self.collects: list[dict] = []

    def submit(self, batch):
        self.submitted.extend(batch)

    def collect(self, timeout=None, min_results=None):
        self.collects.append({"timeout": timeout, "min_results": min_results})
        out, self.ready = self.ready, []
        return out

    def finish(self, rid, result):
        self.ready.append((rid, result))


def fake_receive(rs, ids, paths, lengths):
    """Stands in for the compiled `receive_plans`: records what it was given."""
    return SimpleNamespace(mode=rs.mode, received=(np.asarray(ids), np.asarray(paths), np.asarray(lengths)))


def rollout(n=N):
    return SimpleNamespace(mode=np.zeros(n, np.int32))


def requests(mask, n=N):
    """Host-side `PlanRequests`: env i's qpos is (i, i, i), its goal (10 i, 10 i)."""
    rows = np.arange(n, dtype=np.float32)
    return SimpleNamespace(mask=np.asarray(mask), qpos=np.repeat(rows[:, None], 3, 1),
                           goal=np.repeat(10 * rows[:, None], DOF, 1), attach=np.array([False, True] * (n // 2)))


def planned(start, steps, status=PlanStatus.PLANNED):
    path = np.asarray(start, np.float64) + np.arange(steps + 1)[:, None] * 0.01
    return PlanResult(path=path, status=status, goal=path[-1])


@pytest.fixture
def link():
    return PlannerLink(FakePool(), fake_receive, LENGTH, HORIZON, DOF, wait_s=7.0)


def test_request_ids_carry_the_env_and_a_serial_shared_by_the_lanes(link):
    train, ev = Lane(), Lane(EVAL_ID_OFFSET)
    link.submit(train, requests([True, False, True, False]))
    link.submit(ev, requests([False, True, False, False]))
    link.submit(train, requests([False] * N))  # nothing to send: no serial used
    link.submit(train, requests([False, False, False, True]))
    rids = [rid for rid, *_ in link.pool.submitted]
    assert rids == [(0, 1), (2, 2), (EVAL_ID_OFFSET + 1, 3), (3, 4)]
    assert train.waiting == {(0, 1), (2, 2), (3, 4)} and ev.waiting == {(EVAL_ID_OFFSET + 1, 3)}
    assert [ev.env_index(r) for r in ev.waiting] == [1]
    rid, qpos, goal, attach = link.pool.submitted[2]  # env 1's row of the eval batch
    np.testing.assert_array_equal(qpos, [1, 1, 1])
    np.testing.assert_array_equal(goal, [10, 10])
    assert attach is True


def test_the_other_lanes_plans_are_stashed_and_delivered_to_it_later(link):
    """Plans of eval requests that finish while the training rollout collects wait in the stash; the eval
    rollout's next delivery takes them from there (without asking the pool), at their env's row."""
    train, ev = Lane(), Lane(EVAL_ID_OFFSET)
    link.submit(train, requests([True, False, False, False]))
    link.submit(ev, requests([False, False, True, False]))
    link.pool.finish((EVAL_ID_OFFSET + 2, 2), planned([0.2, 0.2], 3))
    rs = link.deliver(train, rollout(), block=False)  # only the eval plan is done: nothing for training
    assert not hasattr(rs, "received")
    assert list(link.stash) == [(EVAL_ID_OFFSET + 2, 2)] and train.waiting == {(0, 1)}

    calls = len(link.pool.collects)
    counters = Counters()
    rs = link.deliver(ev, rollout(), counters, block=False)
    assert len(link.pool.collects) == calls, "a stashed plan is delivered without polling the pool"
    ids, paths, lens = rs.received
    assert ids.tolist() == [2, N, N, N]  # env 2 of the eval rollout, then padding rows of id N
    assert lens.tolist() == [3, 1, 1, 1]
    np.testing.assert_allclose(paths[0, :4], planned([0.2, 0.2], 3).path, atol=1e-6)
    assert not np.any(paths[1:]) and paths.shape == (N, LENGTH + 1, DOF)
    assert not link.stash and not ev.waiting
    assert counters.plan_status == {"planned": 1} and counters.path_len_sum == 3 and counters.plans_too_long == 0

    # The training plan arrives during an evaluation: the eval lane's collect stashes it for training.
    ev2 = Lane(EVAL_ID_OFFSET)
    link.submit(ev2, requests([True, False, False, False]))
    link.pool.finish((0, 1), planned([0.0, 0.0], 2))
    link.pool.finish((EVAL_ID_OFFSET, 3), failed_result([0.0, 0.0], [1.0, 1.0], "test"))
    link.drain(ev2)
    assert not ev2.waiting and list(link.stash) == [(0, 1)]
    rs = link.deliver(train, rollout(), block=False)
    assert rs.received[0].tolist() == [0, N, N, N] and rs.received[2].tolist() == [2, 1, 1, 1]
    assert not train.waiting and not link.stash


def test_delivery_blocks_only_when_every_env_waits(link):
    lane = Lane()
    assert link.deliver(lane, rollout()) is not None and not link.pool.collects  # nothing out: no poll
    link.submit(lane, requests([True, True, True, False]))
    link.deliver(lane, rollout())
    assert link.pool.collects == [{"timeout": 0.0, "min_results": None}]  # 3 of 4 wait: a poll
    link.submit(lane, requests([False, False, False, True]))
    link.pool.collects.clear()
    link.deliver(lane, rollout())
    assert link.pool.collects == [{"timeout": 0.0, "min_results": None}, {"timeout": 7.0, "min_results": 1}]


def test_failed_and_too_long_plans_are_holds_or_cut_and_counted(link):
    lane = Lane()
    link.submit(lane, requests([True, True, True, False]))
    long = planned([0.1, 0.1], LENGTH + 4)
    link.pool.finish((1, 2), long)
    link.pool.finish((0, 1), failed_result([0.5, -0.5], [1.0, 1.0], "test"))
    link.pool.finish((2, 3), planned([0.3, 0.3], 2, PlanStatus.INTERPOLATED))
    counters = Counters()
    rs = link.deliver(lane, rollout(), counters, block=False)
    ids, paths, lens = rs.received
    # A buffer of 8 waypoints in 60-step episodes: the long plan fails too (never cut inside an episode).
    assert ids.tolist() == [1, 0, 2, N] and lens.tolist() == [0, 0, 2, 1]
    np.testing.assert_allclose(paths[0, :2], long.path[[0, 0]], atol=1e-6)  # the hold [start, start]
    np.testing.assert_allclose(paths[1, :2], [[0.5, -0.5]] * 2, atol=1e-6)
    assert not np.any(paths[0, 2:]) and not np.any(paths[3])
    assert counters.plan_status == {"failed": 2, "interpolated": 1} and counters.plans_too_long == 1
    assert counters.path_len_sum == 1 + 1 + 2  # each hold executes one step
    # A buffer as long as the horizon: the long plan runs up to the buffer's end (the time limit ends it first).
    ids, paths, lens, statuses, too_long = pack_plans([(3, long)], N, LENGTH, LENGTH, DOF)
    assert ids.tolist() == [3, N, N, N] and lens.tolist() == [LENGTH, 1, 1, 1]
    assert statuses == {"planned": 1} and too_long == 1
    np.testing.assert_allclose(paths[0], long.path[: LENGTH + 1], atol=1e-6)


class SlowPool(FakePool):
    """A FakePool whose finished results come out one per `collect` call (the planner answering over time)."""

    def collect(self, timeout=None, min_results=None):
        self.collects.append({"timeout": timeout, "min_results": min_results})
        out, self.ready = self.ready[:1], self.ready[1:]
        return out


def test_an_ordered_delivery_waits_for_every_request_and_installs_them_in_request_order():
    """`ordered` (the trainer's reproducible mode): a delivery waits until the lane's every request is answered, even
    while other envs could step, and installs them in request order whatever order they finish in; another lane's
    results go to the stash as before."""
    link = PlannerLink(SlowPool(), fake_receive, LENGTH, HORIZON, DOF, wait_s=7.0, ordered=True)
    train, ev = Lane(), Lane(EVAL_ID_OFFSET)
    link.submit(ev, requests([True, False, False, False]))
    link.submit(train, requests([False, True, False, True]))
    link.pool.finish((3, 3), planned([0.3, 0.3], 3))
    link.pool.finish((EVAL_ID_OFFSET, 1), planned([0.0, 0.0], 1))
    link.pool.finish((1, 2), planned([0.1, 0.1], 2))
    rs = link.deliver(train, rollout())  # 2 of 4 envs wait: the fast mode would poll once and install env 3 only
    ids, _, lens = rs.received
    assert ids.tolist() == [1, 3, N, N] and lens.tolist() == [2, 3, 1, 1]
    assert not train.waiting and list(link.stash) == [(EVAL_ID_OFFSET, 1)]
    assert [c["min_results"] for c in link.pool.collects] == [None, 1, 1]

"""The planner round trip of the batched collector: device requests out to the host `PlannerPool`, finished
plans back into the rollout state.

A `PlannerLink` serves every rollout of a trainer (training and evaluation) over one pool. Each rollout is
a `Lane`: its id offset (`TRAIN_ID_OFFSET` / `EVAL_ID_OFFSET`) and the ids of its outstanding requests.
A request id is `(env index + offset, serial)`: unique per request (so every request gets its own planner
seed, `planner.request_seed`), with the env recoverable from it. Results collected for one lane that belong
to another (the training rollout's plans that finish during an evaluation) wait in the link's `stash` for
their lane's next delivery.

Delivery order: by default (`ordered=False`, the fast mode) a delivery installs whatever plans have finished when
it looks, waiting only when every env of the lane waits, so an env's plan lands in an iteration that depends on
the planner's timing (and envs that still wait for theirs skip the env step). `ordered=True` (the trainer's
`--reproducible`) waits for every request of the lane and installs them at the iteration that sent them, in
request order: the sequential behaviour of the original (clvrai/mopa-rl, `rl/mopa_rollouts.py`: one env, each
decision planned before the env steps), so the run does not depend on how fast the planner answers.

Plan delivery (`pack_plans`): a failed plan becomes the hold path [start, start] (length 0 to
`rollout.receive_plans`, which also holds the gripper). A plan longer than the path buffer runs up to the
buffer's end if the buffer holds the whole episode (`horizon`: the time limit ends the plan first), else it
fails (`planner.path.fit_path`); either way it is counted as too long.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Protocol

import jax.numpy as jnp
import numpy as np

from mopa_jax.planner.path import fit_path

if TYPE_CHECKING:
    from mopa_jax.envs import Env
    from mopa_jax.planner import PlannerPool
    from mopa_jax.rollout import PlanRequests, RolloutState
    from mopa_jax.training.train_config import TrainConfig

TRAIN_ID_OFFSET = 0
EVAL_ID_OFFSET = 1_000_000


def pack_plans(results: list, num_envs: int, length: int, horizon: int, dof: int):
    """Planner results `[(env index, PlanResult), ...]` as fixed-shape arrays for `rollout.receive_plans`.

    Returns `(ids (N,), paths (N, length + 1, dof), lengths (N,), statuses, too_long)`: rows past the results
    are padding (id N); a failed plan is the hold [start, start] with length 0 (`receive_plans` then holds
    the gripper too). A plan with more than `length` waypoints is never cut where that would change what
    runs: if `length >= horizon` it is installed up to waypoint `length`, which the time limit never lets
    the env pass (the original's behaviour: the episode ends the plan); otherwise it fails. Such plans are
    counted in `too_long`; `statuses` is a Counter of the results' statuses (a failed long plan: "failed").
    """
    ids = np.full((num_envs,), num_envs, np.int32)
    paths = np.zeros((num_envs, length + 1, dof), np.float32)
    lens = np.ones((num_envs,), np.int32)
    statuses, too_long = Counter(), 0
    cut = length >= horizon  # a longer plan would be cut inside the episode otherwise: it fails instead
    for row, (env_id, result) in enumerate(results[:num_envs]):
        status = str(getattr(result.status, "name", result.status)).lower()
        path, long, failed = fit_path(np.asarray(result.path, np.float32), length, cut)
        if long:
            too_long += 1
            if not cut:
                status = "failed"
        ids[row], lens[row] = env_id, 0 if failed else len(path) - 1
        paths[row, : len(path)] = path
        statuses[status] += 1
    return ids, paths, lens, statuses, too_long


class PlanCounters(Protocol):
    """The run counters a delivery updates (`metrics.Counters`)."""

    plan_status: Counter
    plans_too_long: int
    path_len_sum: int


def count_plans(counters: PlanCounters, ids: np.ndarray, lens: np.ndarray, statuses: Counter, too_long: int) -> None:
    """Add one `pack_plans` batch to `counters`: statuses, too-long plans and executed waypoints (a hold: 1)."""
    counters.plan_status.update(statuses)
    counters.plans_too_long += too_long
    counters.path_len_sum += int(np.sum(np.maximum(lens, 1)[ids < len(ids)]))


@dataclass
class Lane:
    """One rollout's side of the link: its request id offset and its outstanding request ids."""

    offset: int = TRAIN_ID_OFFSET
    waiting: set = field(default_factory=set)

    def env_index(self, request_id: tuple[int, int]) -> int:
        """The env of this lane that sent `request_id`."""
        return request_id[0] - self.offset


class PlannerLink:
    """Requests of the batched rollouts to `pool` and its finished plans back into their rollout states.

    Args:
      pool: the started `PlannerPool` (the link does not own it).
      receive: the compiled `rollout.receive_plans` (rs, ids, paths, lengths) -> rs.
      max_path_len / horizon / dof: the path buffer, the episode length and the robot joints (`pack_plans`).
      wait_s: the longest a blocking collect waits for one result.
      ordered: every delivery waits for all of the lane's requests and installs them in request order (module
        docstring); False: it installs what has finished.
    Attributes:
      serial: the last request serial handed out (shared by every lane).
      stash: {request id: PlanResult} collected for a lane other than the collecting one.
    """

    def __init__(self, pool: "PlannerPool", receive: Callable[..., Any], max_path_len: int, horizon: int, dof: int,
                 wait_s: float, ordered: bool = False):
        self.pool, self.receive = pool, receive
        self.max_path_len, self.horizon, self.dof, self.wait_s = max_path_len, horizon, dof, wait_s
        self.ordered = ordered
        self.serial = 0
        self.stash: dict = {}

    def submit(self, lane: Lane, requests: "PlanRequests") -> None:
        """Send the masked rows of host-side `requests` (`jax.device_get`) to the pool under `lane`'s ids."""
        rows = np.flatnonzero(np.asarray(requests.mask))
        if len(rows) == 0:
            return
        qpos, goal, attach = np.asarray(requests.qpos), np.asarray(requests.goal), np.asarray(requests.attach)
        batch = []
        for i in rows:
            self.serial += 1
            rid = (int(i) + lane.offset, self.serial)
            batch.append((rid, qpos[i], goal[i], bool(attach[i])))
            lane.waiting.add(rid)
        self.pool.submit(batch)

    def collect(self, lane: Lane, block: bool, every: bool = False) -> list:
        """Finished `(request id, PlanResult)` pairs of `lane`: the stashed ones if any, else what the pool has done
        (waiting up to `wait_s` for one if `block`), in completion order; with `every`, all of the lane's
        outstanding requests (the pool answers each one, a failure at its deadline at the latest), in request
        order. The other lanes' results go to the stash."""
        mine = [(i, self.stash.pop(i)) for i in list(self.stash) if i in lane.waiting]
        if not mine or every:
            got = self.pool.collect(timeout=0.0)
            while True:
                for i, result in got:
                    if i in lane.waiting:
                        mine.append((i, result))
                    else:
                        self.stash[i] = result
                if not (len(mine) < len(lane.waiting) if every else block and not mine):
                    break
                got = self.pool.collect(timeout=self.wait_s, min_results=1)
                block = every  # without `every`, one wait of up to wait_s
        return sorted(mine, key=lambda pair: pair[0][1]) if every else mine  # by serial: the requests' order

    def deliver(self, lane: Lane, rs: "RolloutState", counters: PlanCounters | None = None,
                block: bool | None = None) -> "RolloutState":
        """Collect `lane`'s finished plans and install them in `rs` (`receive`), counting them in `counters`
        (if given). `block` (default: every env of the lane waits) waits for at least one plan; `ordered` waits
        for all of them."""
        if not lane.waiting:
            return rs
        n = rs.mode.shape[0]
        results = self.collect(lane, len(lane.waiting) == n if block is None else block, every=self.ordered)[:n]
        if not results:
            return rs
        ids, paths, lens, statuses, too_long = pack_plans([(lane.env_index(rid), r) for rid, r in results], n,
                                                          self.max_path_len, self.horizon, self.dof)
        lane.waiting.difference_update(rid for rid, _ in results)
        if counters is not None:
            count_plans(counters, ids, lens, statuses, too_long)
        return self.receive(rs, jnp.asarray(ids), jnp.asarray(paths), jnp.asarray(lens))

    def drain(self, lane: Lane) -> None:
        """Wait for `lane`'s outstanding plans and drop them (an evaluation round's, once its episodes ended)."""
        while lane.waiting:
            lane.waiting.difference_update(i for i, _ in self.collect(lane, block=True))


def start_pool(config: "TrainConfig", env: "Env") -> "PlannerPool":
    """The `PlannerPool` of a training config: `planner.workers` processes (0: one per CPU) on `env`'s scene, its
    solves ending after `planner.iterations` RRT iterations in the reproducible mode, else at the time limit."""
    from mopa_jax.planner import PlannerPool

    planner = config.planner
    return PlannerPool(env.planner_spec(), num_workers=planner.workers or os.cpu_count() or 1,
                       algorithm=planner.algorithm, time_limit=planner.time_limit, seed=config.seed,
                       invalid_target=planner.invalid_target, simplify=planner.simplify,
                       max_iterations=planner.iterations if config.is_reproducible else None)

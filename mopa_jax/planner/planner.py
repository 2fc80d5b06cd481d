"""MotionPlanner: one MoPA motion-planner call, the paper's MP(q, g).

Implements paper Sec. 3.5 ("Motion Planner Implementation") and appendix A.4 on invalid target joint
states. The original code's procedure: clvrai/mopa-rl, `rl/sac_agent.py` (`plan`, `clip_qpos`,
`simple_interpolate`), `rl/mopa_rollouts.py` (the invalid-target back-off) and
`motion_planners/KinematicPlanner.cpp` (the OMPL call); docs/ORIGINAL_CODE.md lists where we follow it.

The procedure, in the paper's order:
1. clip the start's limited joints into [lo + joint_margin, hi - joint_margin]; an invalid start fails;
2. clip the goal into the joint limits; if it is in collision, back it off towards the start by
   `ith_step_size` (Euclidean over the robot joints, never past the start) up to `ith_trials` times
   (the paper's invalid-target handling; `invalid_target="naive"` fails instead, the paper's ablation);
3. check the straight joint-space line start -> goal; if it is free the path is that line (no OMPL);
4. otherwise solve with OMPL RRT-Connect (RRT* selectable) within `time_limit`; only exact solutions
   count; then shorten the path with OMPL's shortcutting (reduceVertices + partialShortcutPath, i.e.
   Geraerts & Overmars 2007, the paper's reference) within `simplify_time`. The paper says paths are
   smoothed by shortcutting; the original code leaves it off (`is_simplified=False`,
   `motion_planners/sampling_based_planner.py`). The paper is authoritative for the method, so it is on
   by default (`simplify=False` reproduces the code);
5. re-sample so that no step moves any joint more than `dq_step`: one waypoint per env step.

Design choices:
- Motion checks (step 3, RRT edges, shortcuts) all use `spec.resolution`, a joint-space step in rad
  (Euclidean): OMPL's resolution fraction is set to `resolution / extent` for every query, so OMPL's
  discrete motion validator and our straight-line check place states identically. Being finer than
  the original's 0.8 * dq_step straight-line spacing, it never steps across a thin obstacle
  (see `PlannerSpec.resolution` for the 2D Push numbers).
- Unlimited joints (2D Push joint0) are planned as real values with bounds
  [min(start, goal) - pi, max(start, goal) + pi], so the path is continuous in the caller's angle (no
  2 pi jumps, no unwrapping) and ends exactly at the requested goal. The arm may swing up to half a turn
  beyond the start or the goal on the way, but the net rotation is goal - start: the "other way round"
  (net goal - start -+ 2 pi, which the original's SO(2) space allowed) is not searched. MoPA goals are
  within dq_mp (1 rad on 2D Push) of the start, where that is the long way.
- The OMPL metric is the Euclidean one over the robot joints (the original summed per-joint
  distances, L1); `planner_range` is used as given. The original's straight-line spacing (0.8 * dq_step) is
  subsumed by the finer `spec.resolution`; the returned path is re-sampled at `dq_step` instead.
- Status: `failed` (path = the start only, `reason` says why), else `goal_adjusted` whenever the goal
  actually used differs from the one asked for (clipped or backed off) and was reached, whichever way;
  otherwise `direct` (goal within dq_step of the start, one step), `interpolated` (straight line) or
  `planned` (RRT). `solver_calls` says whether OMPL ran, so an adjusted goal reached by RRT is
  `goal_adjusted` with `solver_calls == 1`.
- Seeding: OMPL draws every RNG's seed from one process-wide generator. Before each OMPL solve the
  planner reseeds it (with the call's seed, or one derived from the planner's seed and a call counter)
  and builds fresh OMPL objects (planner, samplers, path simplifier), so a seeded query gives the same path
  in any process and after any other query (measured: 300 2D Reach queries planned in two processes, and
  forwards vs backwards in one, gave identical paths).
- Termination: by default the solve ends at `time_limit` and the shortcutting's rounds stop at its time
  budget, so a query near either limit ends differently on a slower or busier CPU. With `max_iterations`
  (the trainer's reproducible mode) the solve ends after that many RRT iterations (an OMPL termination
  condition that counts its evaluations, one per iteration) and the shortcutting runs all its rounds, each
  bounded by OMPL's step counts: the answer depends on the seed alone.
"""

from __future__ import annotations

import enum
import functools
import itertools
import math
import time
import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from mopa_jax.config import INVALID_TARGETS as INVALID_TARGET_CHOICES
from mopa_jax.config import PLANNER_ALGORITHMS
from mopa_jax.planner.collision import CollisionChecker
from mopa_jax.planner.spec import PlannerSpec

ou.setLogLevel(ou.LOG_WARN)
_MAX_SHORTCUT_ROUNDS = 5


class PlanStatus(str, enum.Enum):
    """Outcome of one planner call (see the module docstring for the precedence)."""

    DIRECT = "direct"
    INTERPOLATED = "interpolated"
    PLANNED = "planned"
    GOAL_ADJUSTED = "goal_adjusted"
    FAILED = "failed"


@dataclass(frozen=True)
class PlanResult:
    """One planner answer.

    Attributes:
      path: (H + 1, dof) float64 robot joint waypoints; row 0 is the (clipped) start, the last row the
        reached goal, no step moves a joint more than dq_step. (1, dof) on failure.
      status: the `PlanStatus`.
      goal: (dof,) the goal actually used (after clipping / back-off); the requested goal on failure.
      goal_adjusted: the goal used differs from the requested one.
      plan_time: wall seconds of the whole call.
      solve_time: seconds in the OMPL solve (0 without one).
      simplify_time: seconds in shortcutting (0 without one).
      num_checks: validity checks made by this call.
      solver_calls: OMPL solves made by this call (0 or 1).
      reason: why it failed ("" otherwise).
    """

    path: np.ndarray
    status: PlanStatus
    goal: np.ndarray
    goal_adjusted: bool = False
    plan_time: float = 0.0
    solve_time: float = 0.0
    simplify_time: float = 0.0
    num_checks: int = 0
    solver_calls: int = 0
    reason: str = ""

    @property
    def success(self) -> bool:
        return self.status is not PlanStatus.FAILED

    @property
    def num_steps(self) -> int:
        """H, the number of env steps the path takes (waypoints after the start)."""
        return len(self.path) - 1


def failed_result(start: np.ndarray, goal: np.ndarray, reason: str, **timings) -> PlanResult:
    """A `failed` PlanResult whose path is just `start` (dof,)."""
    return PlanResult(path=np.asarray(start, np.float64).reshape(1, -1).copy(), status=PlanStatus.FAILED,
                      goal=np.asarray(goal, np.float64).copy(), reason=reason, **timings)


def request_seed(base_seed: int, request_id) -> int:
    """A deterministic OMPL seed (>= 1) for `request_id` under `base_seed`, identical in every process."""
    if isinstance(request_id, np.generic):
        request_id = request_id.item()
    key = zlib.crc32(repr(request_id).encode()) ^ (int(base_seed) * 0x9E3779B1)
    return int(key % (2 ** 31 - 2)) + 1


def _make_rrt_connect(si: ob.SpaceInformation, planner_range: float):
    planner = og.RRTConnect(si)
    planner.setRange(planner_range)
    return planner, None


def _make_rrt_star(si: ob.SpaceInformation, planner_range: float):
    planner = og.RRTstar(si)
    planner.setRange(planner_range)
    return planner, ob.PathLengthOptimizationObjective(si)


# name -> factory(si, range) -> (planner, optimization objective or None)
ALGORITHMS: dict[str, Callable] = dict(zip(PLANNER_ALGORITHMS, (_make_rrt_connect, _make_rrt_star)))


def _set_ompl_seed(seed: int) -> None:
    # OMPL logs an error when reseeding after the first RNG was built; reseeding still takes effect for
    # every RNG built afterwards, which is all we need (fresh OMPL objects per solve).
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(seed))
    ou.setLogLevel(level)


def _iteration_limit(iterations: int) -> ob.PlannerTerminationCondition:
    """An OMPL termination condition that is met from its `iterations` + 1-th evaluation on (RRT-Connect evaluates
    it once per iteration)."""
    calls = itertools.count(1)
    return ob.PlannerTerminationCondition(lambda: next(calls) > iterations)


def resample_path(path: np.ndarray, dq_step: float) -> np.ndarray:
    """Subdivide each segment of `path` (n, dof) evenly so no step moves a joint more than `dq_step`.

    Repeated vertices are dropped (a zero step would waste an env step); a path that never moves
    becomes (2, dof): start, start.
    """
    rows = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        largest = float(np.max(np.abs(b - a)))
        if largest == 0.0:
            continue
        n = max(1, math.ceil(largest / dq_step - 1e-9))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        rows.append(a + t * (b - a))
    if len(rows) == 1:
        rows.append(path[-1:])
    return np.concatenate(rows, axis=0)


@functools.lru_cache(maxsize=4096)
def _coarse_to_fine(n: int) -> np.ndarray:
    """(n,) fractions k/n, k = 1..n, the end first, then ever finer halvings: collisions are found early."""
    order, seen = [n], np.zeros(n + 1, bool)
    seen[0] = seen[n] = True
    step = 1 << max(0, (n - 1).bit_length())
    while step >= 1:
        for k in range(step, n, step):
            if not seen[k]:
                seen[k] = True
                order.append(k)
        step >>= 1
    fractions = np.asarray(order, np.float64) / n
    fractions.setflags(write=False)
    return fractions


class MotionPlanner:
    """MoPA's MP(q, g) on a task's `PlannerSpec` (host side; OMPL + CPU MuJoCo, no JAX).

    Args:
      spec: the task's planner spec.
      algorithm: a key of `ALGORITHMS` ("rrt_connect" or "rrt_star").
      time_limit: seconds per OMPL solve (default spec.time_limit).
      simplify: shortcut RRT paths (paper: on).
      simplify_time: seconds budget of the shortcutting.
      seed: base seed of OMPL's RNG (None: OMPL's own random seed).
      invalid_target: "backoff" (the paper's invalid-target handling) or "naive" (fail on an invalid goal).
      max_iterations: end a solve after this many RRT iterations instead of at `time_limit`, and shortcut
        with no time budget (None: timed; module docstring, Termination).
    """

    def __init__(self, spec: PlannerSpec, algorithm: str = "rrt_connect", time_limit: float | None = None,
                 simplify: bool = True, simplify_time: float = 0.1, seed: int | None = None,
                 invalid_target: str = "backoff", max_iterations: int | None = None):
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown planner algorithm {algorithm!r}; choices: {', '.join(ALGORITHMS)}")
        if invalid_target not in INVALID_TARGET_CHOICES:
            raise ValueError(f"unknown invalid_target {invalid_target!r}; choices: {', '.join(INVALID_TARGET_CHOICES)}")
        self.spec = spec
        self.algorithm = algorithm
        self.time_limit = float(spec.time_limit if time_limit is None else time_limit)
        if not self.time_limit > 0:
            raise ValueError(f"time_limit must be > 0, got {self.time_limit}")
        self.simplify = simplify
        self.simplify_time = float(simplify_time)
        if max_iterations is not None and max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1 or None, got {max_iterations}")
        self.max_iterations = max_iterations
        self.seed = seed
        self.invalid_target = invalid_target
        self.checker = CollisionChecker(spec)
        self.dof = spec.dof
        self.nq = self.checker.model.nq
        self.resolution = float(spec.resolution)
        self.num_solves = 0
        self._num_calls = 0
        ou.setLogLevel(ou.LOG_WARN)

    # ---- input checks --------------------------------------------------------------------------

    def _validate(self, qpos_full, goal) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.asarray(qpos_full, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        if qpos.shape != (self.nq,):
            raise ValueError(f"qpos_full must have shape ({self.nq},), got {qpos.shape}")
        if goal.shape != (self.dof,):
            raise ValueError(f"goal must have shape ({self.dof},) (robot joints), got {goal.shape}")
        if not np.all(np.isfinite(qpos)):
            raise ValueError(f"qpos_full has non-finite entries: {qpos}")
        if not np.all(np.isfinite(goal)):
            raise ValueError(f"goal has non-finite entries: {goal}")
        return qpos, goal

    def _clip(self, q: np.ndarray, margin: float) -> np.ndarray:
        c = self.checker
        lo = np.where(c.limited, c.lower + margin, -np.inf)
        hi = np.where(c.limited, c.upper - margin, np.inf)
        return np.clip(q, lo, hi)

    def _prepare(self, qpos_full, attach: bool) -> np.ndarray:
        """Load the passive state (and the grasp) into the checker; return the clipped start (dof,)."""
        c = self.checker
        if attach:
            if self.spec.attached is None:
                raise ValueError("attach=True needs a spec with an `attached` object; this spec has none")
            c.attach(qpos_full)
        else:
            c.detach()
        c.set_passive(qpos_full)
        return self._clip(qpos_full[c.robot_qpos_ids], self.spec.joint_margin)

    # ---- the pieces ----------------------------------------------------------------------------

    def line_is_free(self, start: np.ndarray, goal: np.ndarray, goal_known_valid: bool = False) -> bool:
        """True iff every state on start -> goal (dof,) at `resolution` spacing (start excluded) is valid.

        The states are checked coarse to fine (the goal first, then ever finer halvings), so a colliding line
        stops early; `goal_known_valid` skips the goal when the caller has just checked it.
        """
        delta = goal - start
        n = max(1, math.ceil(float(np.linalg.norm(delta)) / self.resolution - 1e-9))
        fractions = _coarse_to_fine(n)[1:] if goal_known_valid else _coarse_to_fine(n)
        check = self.checker.robot_validity_fn()
        for q in (start + fractions[:, None] * delta).tolist():
            if not check(q):
                return False
        return True

    def _back_off(self, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray | None, str]:
        check = self.checker.robot_validity_fn()
        step = self.spec.ith_step_size
        for _ in range(self.spec.ith_trials):
            to_start = start - goal
            dist = float(np.linalg.norm(to_start))
            if dist <= step:
                return None, "invalid goal: backing off reached the start"
            goal = goal + (step / dist) * to_start
            if check(goal.tolist()):
                return goal, ""
        return None, f"invalid goal: still in collision after {self.spec.ith_trials} back-off steps"

    def _bounds(self, start: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.checker
        lo = np.where(c.limited, c.lower, np.minimum(start, goal) - np.pi)
        hi = np.where(c.limited, c.upper, np.maximum(start, goal) + np.pi)
        return lo, hi

    def _solve(self, start: np.ndarray, goal: np.ndarray, seed: int | None):
        """OMPL solve + shortcut; returns (path (n, dof) or None, solve_time, simplify_time, reason)."""
        if seed is not None:
            _set_ompl_seed(seed)
        dof = self.dof
        space = ob.RealVectorStateSpace(dof)
        bounds = ob.RealVectorBounds(dof)
        lo, hi = self._bounds(start, goal)
        for i in range(dof):
            bounds.setLow(i, float(lo[i]))
            bounds.setHigh(i, float(hi[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        check = self.checker.robot_validity_fn(check_limits=False)  # OMPL's bounds are the joint limits
        setup.setStateValidityChecker(lambda state: check(state[0:dof]))
        si = setup.getSpaceInformation()
        si.setStateValidityCheckingResolution(min(0.5, self.resolution / space.getMaximumExtent()))
        planner, objective = ALGORITHMS[self.algorithm](si, self.spec.planner_range)
        setup.setPlanner(planner)
        if objective is not None:
            setup.setOptimizationObjective(objective)
        s0, s1 = space.allocState(), space.allocState()
        for i in range(dof):
            s0[i] = float(start[i])
            s1[i] = float(goal[i])
        setup.setStartAndGoalStates(s0, s1)
        setup.setup()

        self.num_solves += 1
        t0 = time.perf_counter()
        if self.max_iterations is None:
            status, budget = setup.solve(self.time_limit), f"{self.time_limit:g} s"
        else:
            status, budget = setup.solve(_iteration_limit(self.max_iterations)), f"{self.max_iterations} iterations"
        solve_time = time.perf_counter() - t0
        if not setup.haveExactSolutionPath():
            return None, solve_time, 0.0, f"no exact solution within {budget} ({status.asString()})"
        path = setup.getSolutionPath()
        simplify_time = 0.0
        if self.simplify:
            t1 = time.perf_counter()
            self._shortcut(si, path, t1 + self.simplify_time if self.max_iterations is None else math.inf)
            simplify_time = time.perf_counter() - t1
        states = np.array([[s[i] for i in range(dof)] for s in path.getStates()], dtype=np.float64)
        del setup, planner, path
        return states, solve_time, simplify_time, ""

    @staticmethod
    def _shortcut(si: ob.SpaceInformation, path: og.PathGeometric, deadline: float) -> None:
        # Each OMPL call is bounded by its default step counts (~ the number of path states); the budget is
        # checked between calls.
        simplifier = og.PathSimplifier(si)
        simplifier.reduceVertices(path)
        for _ in range(_MAX_SHORTCUT_ROUNDS):
            if time.perf_counter() >= deadline or not simplifier.partialShortcutPath(path):
                break
        if time.perf_counter() < deadline:
            simplifier.reduceVertices(path)

    # ---- the public call -----------------------------------------------------------------------

    def straight_line_free(self, qpos_full, goal, attach: bool = False) -> bool:
        """True iff the clipped start of `qpos_full` (nq,), the clipped `goal` (dof,) and the line between are valid."""
        qpos, goal = self._validate(qpos_full, goal)
        start = self._prepare(qpos, attach)
        goal = self._clip(goal, 0.0)
        return self.checker.is_valid_robot(start.tolist()) and self.line_is_free(start, goal)

    def plan(self, qpos_full, goal, attach: bool = False, seed: int | None = None) -> PlanResult:
        """Plan from the robot joints of `qpos_full` (nq,) to `goal` (dof,); never raises for planning failure.

        Args:
          qpos_full: (nq,) full state; its non-robot entries are held fixed.
          goal: (dof,) robot joint goal.
          attach: plan with `spec.attached` held by the gripper (grasp-aware planning).
          seed: OMPL seed for this call (default: derived from the planner's seed, if any).
        Returns:
          A `PlanResult`.
        Raises:
          ValueError: wrong shapes, non-finite values, or attach=True without an attachable object.
        """
        t0 = time.perf_counter()
        qpos, requested = self._validate(qpos_full, goal)
        self._num_calls += 1
        if seed is None and self.seed is not None:
            seed = request_seed(self.seed, self._num_calls)
        checks0 = self.checker.num_checks
        start = self._prepare(qpos, attach)

        def finish(path=None, status=None, goal=None, reason="", **extra) -> PlanResult:
            timing = dict(plan_time=time.perf_counter() - t0, num_checks=self.checker.num_checks - checks0, **extra)
            if path is None:
                return failed_result(start, requested, reason, **timing)
            return PlanResult(path=resample_path(path, self.spec.dq_step), status=status, goal=goal,
                              goal_adjusted=status is PlanStatus.GOAL_ADJUSTED, **timing)

        if not self.checker.is_valid_robot(start.tolist()):
            pairs = self.checker.colliding_pairs(self.checker.robot_to_full(start))
            return finish(reason=f"start state invalid (colliding pairs: {pairs or 'none; out of limits'})")

        goal = self._clip(requested, 0.0)
        if not self.checker.is_valid_robot(goal.tolist()):
            if self.invalid_target == "naive":
                return finish(reason="invalid goal (naive invalid-target handling)")
            goal, reason = self._back_off(start, goal)
            if goal is None:
                return finish(reason=reason)
        adjusted = not np.array_equal(goal, requested)

        if self.line_is_free(start, goal, goal_known_valid=True):
            near = float(np.max(np.abs(goal - start))) <= self.spec.dq_step
            status = PlanStatus.GOAL_ADJUSTED if adjusted else (PlanStatus.DIRECT if near else PlanStatus.INTERPOLATED)
            return finish(np.stack([start, goal]), status, goal)

        states, solve_time, simplify_time, reason = self._solve(start, goal, seed)
        timing = dict(solve_time=solve_time, simplify_time=simplify_time, solver_calls=1)
        if states is None:
            return finish(reason=reason, **timing)
        states[0], states[-1] = start, goal
        status = PlanStatus.GOAL_ADJUSTED if adjusted else PlanStatus.PLANNED
        return finish(states, status, goal, **timing)

"""PlannerPool: MoPA planner calls in worker processes, asynchronous submit / collect (docs/ARCHITECTURE.md).

Each worker process (started with 'spawn': the parent runs JAX threads, so never 'fork'; with
`JAX_PLATFORMS=cpu`, `mopa_jax.cpu_children`: a JAX that its imports bring in never takes GPU memory) rebuilds its
own `MotionPlanner` from the picklable `PlannerSpec`; OMPL's bindings never release the GIL, so
processes, not threads, give parallelism. Requests and results cross as numpy arrays and plain tuples (a
`PlanResult` is rebuilt in the parent).

Scheduling: requests wait in one shared queue; each worker holds at most `max_inflight` of them (4: it
always has the next ones at hand when it finishes one), new ones go to the worker holding the fewest, so
fast workers take more (load balancing). Traffic is batched both ways: the parent sends each worker all the
tasks it hands it at once in one message, and a worker sends its answers back as a list, flushed whenever it
runs out of work or every 2 ms, so a steady stream costs a pipe message per few requests, not a round trip
each. `submit` sends what it can at once; a dispatcher thread in the parent reads results, feeds workers as
they free up (so they stay busy while the caller does other work between `submit` and `collect`), and
watches for crashes (process sentinels) and deadlines. Every pipe is used under one lock.

Failures: a worker that dies, or whose current request runs past `deadline` seconds, is killed and
restarted. After a crash the request it was working on is retried once (the worker may have died of
something else, or before starting it) and answered `failed` with the reason if it crashes a worker
again; after a deadline overrun it is answered `failed` at once; requests queued behind it go back to
the front of the queue. A worker that cannot even start (bad spec) makes every later call raise.
`close()` (or leaving the `with` block) stops every child process.
"""

from __future__ import annotations

import collections
import itertools
import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing import connection as mp_connection
from typing import Any, Callable, Sequence

import numpy as np

from mopa_jax.cpu_children import cpu_only_children
from mopa_jax.planner.planner import MotionPlanner, PlanResult, PlanStatus, failed_result, request_seed
from mopa_jax.planner.spec import PlannerSpec

_POLL_SECONDS = 0.02
_JOIN_SECONDS = 2.0
_FLUSH_SECONDS = 0.002  # a worker sends its finished answers at least this often while it has more queued
_UNTIMED_DEADLINE_S = 60.0  # a hung worker's deadline when solves end on an iteration count, not a time limit


# ---- worker process ------------------------------------------------------------------------------

def _to_wire(result: PlanResult) -> tuple:
    """A PlanResult as a plain tuple: it pickles in about half the time of the dataclass with its enum."""
    return (result.path, result.status.value, result.goal, result.goal_adjusted, result.plan_time,
            result.solve_time, result.simplify_time, result.num_checks, result.solver_calls, result.reason)


def _from_wire(fields: tuple) -> PlanResult:
    path, status, goal, adjusted, plan_time, solve_time, simplify_time, checks, calls, reason = fields
    return PlanResult(path=path, status=PlanStatus(status), goal=goal, goal_adjusted=adjusted, plan_time=plan_time,
                      solve_time=solve_time, simplify_time=simplify_time, num_checks=checks, solver_calls=calls,
                      reason=reason)


def _run_task(planner: MotionPlanner, payload) -> tuple:
    qpos, goal, attach, seed = payload
    try:
        return _to_wire(planner.plan(qpos, goal, attach=attach, seed=seed))
    except Exception as err:  # noqa: BLE001 - a planner bug must not kill the worker
        return _to_wire(failed_result(qpos[planner.checker.robot_qpos_ids], goal, f"worker error: {err!r}"))


def _worker_main(conn, spec: PlannerSpec, planner_kwargs: dict) -> None:
    """Worker loop: build a MotionPlanner, then answer batches of (tag, plan request) until None/EOF.

    Every message from the parent is a list of tasks; the worker queues them locally and answers in the order
    it received them. Answers go back as lists
    of (tag, result), flushed whenever the local queue runs dry or `_FLUSH_SECONDS` have passed since the last
    flush, so a steady stream costs one pipe message per few requests and the parent always knows within one
    request what the worker is doing.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's business; it closes the pool.
    try:
        planner = MotionPlanner(spec, **planner_kwargs)
    except Exception:  # noqa: BLE001 - reported to the parent, which raises it with context
        conn.send(("error", traceback.format_exc()))
        return
    conn.send(("ready", os.getpid()))
    pending: collections.deque = collections.deque()
    answers: list = []
    last_flush = time.perf_counter()

    def receive(block: bool) -> bool:
        """Move every waiting message into `pending`; False once the parent says stop."""
        while block or conn.poll():
            msg = conn.recv()
            if msg is None:
                return False
            pending.extend(msg)
            block = False
        return True

    try:
        while True:
            if not receive(block=not pending and not answers):
                break
            if not pending:
                conn.send(("results", answers))
                answers, last_flush = [], time.perf_counter()
                continue
            tag, payload = pending.popleft()
            answers.append((tag, _run_task(planner, payload)))
            now = time.perf_counter()
            if now - last_flush >= _FLUSH_SECONDS or (not pending and not conn.poll()):
                conn.send(("results", answers))
                answers, last_flush = [], now
    except (EOFError, OSError):
        pass


# ---- parent side ---------------------------------------------------------------------------------

@dataclass
class _Task:
    tag: int
    request_id: Any
    payload: tuple
    crashes: int = 0  # worker deaths while this task was the one being worked on


@dataclass
class _Worker:
    index: int
    process: Any
    conn: Any
    ready: bool = False
    pid: int | None = None
    busy_since: float | None = None  # start of the current request (or of startup, until "ready")
    dead: bool = False  # its pipe broke or its process exited; restarted by the next _service
    # tag -> _Task, in the order sent (the worker answers in that order)
    inflight: dict = field(default_factory=dict)


class PlannerPool:
    """A pool of planner worker processes with asynchronous submit / collect.

    Args:
      spec: the task's `PlannerSpec` (sent to every worker).
      num_workers: worker processes (default: os.cpu_count()).
      time_limit: OMPL solve limit per request (default spec.time_limit).
      deadline: seconds one request may run in a worker before the worker is declared hung, killed and
        restarted (default 2 * (time_limit + simplify_time) + 2; with `max_iterations`, 60).
      seed: base seed; request `i` is planned with `request_seed(seed, i)` whichever worker takes it,
        so results match an in-process `MotionPlanner.plan(..., seed=request_seed(seed, i))`.
      max_inflight: requests a worker holds at once (its local queue; more hides the refill latency, fewer
        balances the end of a batch better).
      start_method: "spawn" or "forkserver" (never fork: the parent may run JAX threads).
      startup_timeout: seconds a new worker may take to build its planner.
      **planner_kwargs: forwarded to `MotionPlanner` (algorithm, simplify, simplify_time, invalid_target,
        max_iterations).
    """

    def __init__(self, spec: PlannerSpec, num_workers: int | None = None, time_limit: float | None = None,
                 deadline: float | None = None, seed: int | None = None, max_inflight: int = 4,
                 start_method: str = "spawn", startup_timeout: float = 120.0, **planner_kwargs):
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(f"start_method must be 'spawn' or 'forkserver' (not fork: JAX threads), "
                             f"got {start_method!r}")
        self.spec = spec
        self.num_workers = int(num_workers or os.cpu_count() or 1)
        if self.num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        self.time_limit = float(spec.time_limit if time_limit is None else time_limit)
        simplify_time = float(planner_kwargs.get("simplify_time", 0.1))
        if deadline is None:  # iteration-limited solves (`max_iterations`) take as long as the CPU needs
            timed = planner_kwargs.get("max_iterations") is None
            deadline = 2.0 * (self.time_limit + simplify_time) + 2.0 if timed else _UNTIMED_DEADLINE_S
        self.deadline = float(deadline)
        self.seed = seed
        self.max_inflight = max(1, int(max_inflight))
        self.startup_timeout = float(startup_timeout)
        self._planner_kwargs = dict(planner_kwargs, time_limit=self.time_limit, seed=None)
        self._ctx = mp.get_context(start_method)
        # Fail fast, here and with the real exception, on a spec or options the workers could not load.
        model = MotionPlanner(spec, **self._planner_kwargs).checker.model
        self.nq, self.dof = int(model.nq), spec.dof

        self._cv = threading.Condition()
        self._queue: collections.deque[_Task] = collections.deque()
        self._done: dict[Any, PlanResult] = {}
        self._outstanding: set = set()
        self._tags = itertools.count(1)
        self._closing = False
        self._closed = False
        self._fatal: str | None = None
        self.num_restarts = 0
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._workers = [self._spawn(i, time.monotonic()) for i in range(self.num_workers)]
        self._thread = threading.Thread(target=self._run, name="PlannerPool-dispatch", daemon=True)
        self._thread.start()

    # ---- context manager / lifetime ------------------------------------------------------------

    def __enter__(self) -> "PlannerPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the dispatcher and every worker (graceful, then kill); outstanding requests are dropped."""
        if self._closed:
            return
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._wake()
        self._thread.join()
        for w in self._workers:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        end = time.monotonic() + _JOIN_SECONDS
        for w in self._workers:
            w.process.join(max(0.0, end - time.monotonic()))
        for w in self._workers:
            self._kill(w)
        os.close(self._wake_r)
        os.close(self._wake_w)
        self._closed = True

    def wait_ready(self, timeout: float | None = None) -> None:
        """Block until every worker has built its planner (optional; requests queue up meanwhile)."""
        with self._cv:
            if not self._wait_until(lambda: all(w.ready for w in self._workers), timeout):
                raise TimeoutError(f"planner workers not ready after {timeout} s")

    @property
    def worker_pids(self) -> list[int]:
        """PIDs of the current worker processes."""
        with self._cv:
            return [w.process.pid for w in self._workers]

    # ---- requests ------------------------------------------------------------------------------

    def submit(self, ids, qpos: np.ndarray | None = None, goals: np.ndarray | None = None,
               attach: Sequence[bool] | None = None) -> None:
        """Queue a batch of plan requests and return at once.

        Either `submit(ids (B,), qpos (B, nq), goals (B, dof), attach (B,) or None)` with arrays, or
        `submit(requests)` with an iterable of (request_id, qpos_full (nq,), goal (dof,), attach) tuples.
        Request ids must be hashable and not already outstanding (numpy scalars become Python scalars).
        """
        batch = self._as_requests(None, ids, qpos, goals, attach) if qpos is not None \
            else self._as_requests(ids, None, None, None, None)
        with self._cv:
            self._check_open()
            rids = [rid for rid, *_ in batch]
            dup = [rid for rid in rids if rid in self._outstanding] or \
                [rid for rid, n in collections.Counter(rids).items() if n > 1]
            if dup:
                raise ValueError(f"request ids already outstanding or repeated: {dup[:5]}")
            for rid, q, g, a in batch:
                self._outstanding.add(rid)
                seed = None if self.seed is None else request_seed(self.seed, rid)
                self._queue.append(_Task(self._new_tag(), rid, (q, g, a, seed)))
            self._dispatch()  # send now from this thread; the dispatcher thread handles the rest

    def collect(self, timeout: float | None = None, min_results: int | None = None) -> list[tuple[Any, PlanResult]]:
        """Finished (request_id, PlanResult) pairs, in completion order.

        Waits until `min_results` are ready (default: every outstanding request) or `timeout` seconds pass
        (None: no limit; 0: return at once what is done), then returns everything done so far.
        """
        with self._cv:
            self._check_open()
            target = len(self._outstanding) if min_results is None else min(min_results, len(self._outstanding))
            self._wait_until(lambda: len(self._done) >= target, timeout)
            out = list(self._done.items())
            self._done.clear()
            self._outstanding.difference_update(rid for rid, _ in out)
            return out

    # ---- helpers (caller side) -----------------------------------------------------------------

    def _wait_until(self, done: Callable[[], bool], timeout: float | None) -> bool:
        """Wait on the pool's condition (held by the caller) until `done()`, raising a worker's fatal error;
        False if `timeout` seconds (None: no limit) passed first."""
        end = None if timeout is None else time.monotonic() + timeout
        while not done():
            self._raise_if_fatal()
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return False
            self._cv.wait(left)
        return True

    def _as_requests(self, requests, ids, qpos, goals, attach) -> list[tuple]:
        if requests is not None:
            if ids is not None or qpos is not None or goals is not None:
                raise ValueError("pass either `requests` tuples or `ids`/`qpos`/`goals` arrays, not both")
            batch = [(r[0], r[1], r[2], bool(r[3]) if len(r) > 3 else False) for r in requests]
        else:
            if ids is None or qpos is None or goals is None:
                raise ValueError("submit needs `requests` tuples or all of `ids`, `qpos`, `goals`")
            qpos, goals = np.asarray(qpos, np.float64), np.asarray(goals, np.float64)
            if qpos.ndim != 2 or goals.ndim != 2 or len(qpos) != len(goals) or len(ids) != len(qpos):
                raise ValueError(f"expected ids (B,), qpos (B, {self.nq}), goals (B, {self.dof}); got "
                                 f"{len(ids)} ids, qpos {qpos.shape}, goals {goals.shape}")
            attach = np.zeros(len(ids), bool) if attach is None else np.asarray(attach, bool).reshape(len(ids))
            batch = list(zip(ids, qpos, goals, attach.tolist()))
        out = []
        for rid, q, g, a in batch:
            rid = rid.item() if isinstance(rid, np.generic) else rid
            q, g = np.asarray(q, np.float64), np.asarray(g, np.float64)
            if q.shape != (self.nq,) or g.shape != (self.dof,):
                raise ValueError(f"request {rid!r}: qpos must be ({self.nq},) and goal ({self.dof},), "
                                 f"got {q.shape} and {g.shape}")
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(g))):
                raise ValueError(f"request {rid!r}: non-finite qpos or goal")
            if a and self.spec.attached is None:
                raise ValueError(f"request {rid!r}: attach=True but the spec has no attached object")
            out.append((rid, q, g, bool(a)))
        return out

    def _new_tag(self) -> int:
        return next(self._tags)

    def _check_open(self) -> None:
        if self._closing or self._closed:
            raise RuntimeError("PlannerPool is closed")
        self._raise_if_fatal()

    def _raise_if_fatal(self) -> None:
        if self._fatal is not None:
            raise RuntimeError(f"PlannerPool failed (a worker could not start, or the dispatcher died):\n{self._fatal}")

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    # ---- dispatcher thread ---------------------------------------------------------------------

    def _spawn(self, index: int, now: float) -> _Worker:
        parent_conn, child_conn = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child_conn, self.spec, self._planner_kwargs),
                                 name=f"planner-worker-{index}", daemon=True)
        with cpu_only_children():  # a worker never needs the GPU, though the parent's main module may import JAX
            proc.start()
        child_conn.close()
        w = _Worker(index=index, process=proc, conn=parent_conn)
        w.busy_since = now  # startup clock, until "ready"
        return w

    @staticmethod
    def _kill(w: _Worker) -> None:
        if w.process.is_alive():
            w.process.kill()
        w.process.join(_JOIN_SECONDS)
        try:
            w.conn.close()
        except OSError:
            pass

    def _run(self) -> None:
        try:
            self._loop()
        except Exception:  # noqa: BLE001 - a dispatcher bug must make calls raise, not hang
            with self._cv:
                self._fatal = self._fatal or f"dispatcher thread failed:\n{traceback.format_exc()}"
                self._cv.notify_all()

    def _loop(self) -> None:
        while True:
            with self._cv:
                if self._closing:
                    return
                self._dispatch()
                waitables = [w.conn for w in self._workers] + [w.process.sentinel for w in self._workers]
            signalled = set(mp_connection.wait(waitables + [self._wake_r], timeout=_POLL_SECONDS))
            with self._cv:
                if self._closing:
                    return
                try:
                    while os.read(self._wake_r, 4096):
                        pass
                except BlockingIOError:
                    pass
                now = time.monotonic()
                for i, w in enumerate(self._workers):
                    self._service(i, w, now, w.conn in signalled, w.process.sentinel in signalled)
                self._cv.notify_all()
                if self._fatal is not None:
                    return  # every call raises from now on; close() still cleans up

    def _dispatch(self) -> None:
        """Hand queued tasks to ready workers, each to the one holding the fewest (load balancing: a batch of as
        many tasks as workers is spread one per worker, not max_inflight to the first), one message per worker."""
        if not self._queue:
            return
        free = [w for w in self._workers if w.ready and not w.dead and len(w.inflight) < self.max_inflight]
        if not free:
            return
        now = time.monotonic()
        sends: dict[int, list] = {}
        while self._queue and free:
            w = min(free, key=lambda worker: len(worker.inflight))
            task = self._queue.popleft()
            if not w.inflight:
                w.busy_since = now
            w.inflight[task.tag] = task
            sends.setdefault(w.index, []).append(task)
            if len(w.inflight) >= self.max_inflight:
                free.remove(w)
        for index, tasks in sends.items():
            w = self._workers[index]
            try:
                w.conn.send([(task.tag, task.payload) for task in tasks])
            except (OSError, ValueError):  # dead pipe: _service restarts the worker; the tasks wait in the queue
                for task in reversed(tasks):
                    del w.inflight[task.tag]
                    self._queue.appendleft(task)
                w.dead = True

    def _service(self, i: int, w: _Worker, now: float, readable: bool = True, exited: bool = False) -> None:
        """Drain worker i's messages, then restart it if it died or overran its deadline."""
        if readable:
            try:
                while w.conn.poll():
                    kind, payload = w.conn.recv()
                    if kind == "results":
                        for tag, out in payload:
                            self._deliver(w.inflight.pop(tag), out)
                        w.busy_since = now if w.inflight else None
                    elif kind == "ready":
                        w.ready, w.pid, w.busy_since = True, payload, None
                    else:
                        self._fatal = payload
            except (EOFError, OSError):
                w.dead = True
        if exited or w.dead:
            if w.process.is_alive():  # a broken pipe of a live worker: treat it as a crash
                self._kill(w)
            if not w.ready:
                self._fatal = self._fatal or f"worker {i} exited with code {w.process.exitcode} before it was ready"
                return
            self._replace(i, w, now, f"planner worker process died (exit code {w.process.exitcode})", retry=True)
        elif w.busy_since is not None:
            limit = self.deadline if w.ready else self.startup_timeout
            if now - w.busy_since > limit:
                if not w.ready:
                    self._kill(w)
                    self._fatal = f"worker {i} not ready after {self.startup_timeout} s"
                    return
                self._replace(i, w, now, f"planner worker killed: request ran past the {self.deadline:g} s deadline",
                              retry=False)

    def _replace(self, i: int, w: _Worker, now: float, reason: str, retry: bool) -> None:
        """Kill and restart worker i. Its current task is retried once after a crash (the worker may have
        died of something else, or before it even started the task) and answered `failed` after a second
        crash or a deadline overrun; the tasks queued behind it go back to the front of the queue."""
        self._kill(w)
        if w.inflight:
            tasks = list(w.inflight.values())
            current = tasks.pop(0)  # the worker answers in send order: the first is the one it was on
            current.crashes += 1
            if retry and current.crashes < 2:
                tasks.insert(0, current)
            else:
                self._deliver(current, None, reason)
            self._queue.extendleft(reversed(tasks))
            w.inflight.clear()
        self.num_restarts += 1
        self._workers[i] = self._spawn(i, now)

    def _deliver(self, task: _Task, payload, reason: str = "") -> None:
        if payload is None:
            qpos, goal = task.payload[0], task.payload[1]
            payload = failed_result(qpos[np.asarray(self.spec.robot_qpos_ids)], goal, reason)
        else:
            payload = _from_wire(payload)
        if task.request_id in self._outstanding:
            self._done[task.request_id] = payload

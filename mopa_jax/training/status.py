"""The training loop's status line (`Trainer.run`, `TrainConfig.status_interval_s`).

`Trainer.run` takes a `Snapshot` of its running totals when it starts and whenever it prints; a line
describes the window between two snapshots (`status_line`), and is printed right after the first loop
iteration (the compiles are done) and then every `status_interval_s` seconds of wall clock (`due`).
Everything here is pure: the numbers in, a string out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

# The loop phases `metrics.PhaseTimer` times (metrics.csv's time_* columns): a training iteration's four, then the
# evaluations and the checkpoints between iterations; the rest of a window is "other".
PHASES = ("decide", "planner_wait", "env_step", "update", "eval", "checkpoint")


@dataclass(frozen=True)
class Snapshot:
    """Running totals of a training run at one moment.

    Attributes:
      clock: `time.perf_counter()` when taken.
      env_steps / updates: `Counters.env_steps` / `Counters.updates`.
      decisions: policy decisions finished (option transitions: stored minus reused).
      planner_decisions: of which were sent to the planner (`Counters.planner_transitions`).
      plans: planner results received.
      episodes / successes: training episodes finished, and how many of them succeeded.
      phase_s: host seconds per loop phase (`PHASES`) since the run started.
      planner_steps / planner_steps_max: sum and largest H of the stored planner options.
      episode_return_sum: summed returns of the finished training episodes.
      q_mean: the critics' mean Q on the last update chunk's batches (nan before the first update).
    """

    clock: float
    env_steps: int = 0
    updates: int = 0
    decisions: int = 0
    planner_decisions: int = 0
    plans: int = 0
    episodes: int = 0
    successes: int = 0
    phase_s: Mapping[str, float] = field(default_factory=dict)
    planner_steps: int = 0
    planner_steps_max: int = 0
    episode_return_sum: float = 0.0
    q_mean: float = math.nan


def due(now: float, last: float | None, interval: float) -> bool:
    """Whether a status line is due at `now`: never with `interval` 0 (off), at once if none was printed yet
    (`last` None), else once `interval` seconds have passed since `last`."""
    return interval > 0 and (last is None or now - last >= interval)


def rate(count: float, seconds: float) -> float:
    """`count` per second over `seconds` (a zero window counts as 1 ns)."""
    return count / max(seconds, 1e-9)


def phase_shares(phase_s: Mapping[str, float], total_s: float) -> dict[str, float]:
    """Each of `PHASES`' share of `total_s` seconds (a zero total counts as 1 s)."""
    total = total_s or 1.0
    return {phase: phase_s.get(phase, 0.0) / total for phase in PHASES}


def _num(x: float) -> str:
    """A rate for the status line: whole numbers with thousands separators, one decimal below 10."""
    return f"{x:,.0f}" if x >= 10 else f"{x:.1f}"


def format_status(*, elapsed_s: float, env_steps: int, total_steps: int, steps_per_s: float,
                  success: float | None, planner_fraction: float | None, plans_per_s: float | None,
                  updates: int, shares: Mapping[str, float], extra: tuple[str, ...] = ()) -> str:
    """One status line.

    Args:
      elapsed_s: the run's wall clock (shown as minutes:seconds).
      success: training success rate of the window's finished episodes; None (shown "(no episode ended yet)") if
        none finished (with many envs and a long horizon none ends for a while unless it succeeds).
      planner_fraction: share of the window's decisions sent to the planner; None ("-") if none finished.
      plans_per_s: planner results per second; None leaves the planner out (an algo without a planner).
      shares: {phase: share of the window's wall time} for `PHASES`; the rest is shown as "other".
      extra: more parts, shown before the time split (`diagnostics`).
    """
    minutes, seconds = divmod(int(elapsed_s), 60)
    parts = [f"[{minutes:3d}:{seconds:02d}] {env_steps:,}/{total_steps:,} env steps",
             f"{_num(steps_per_s)} steps/s",
             f"success {'(no episode ended yet)' if success is None else f'{success:.2f}'}"]
    if plans_per_s is not None:
        fraction = "-" if planner_fraction is None else f"{planner_fraction:.2f}"
        parts.append(f"planner {fraction} ({_num(plans_per_s)} plans/s)")
    parts.append(f"updates {updates:,}")
    parts.extend(extra)
    split = {phase: shares.get(phase, 0.0) for phase in PHASES}
    split["other"] = max(0.0, 1.0 - sum(split.values()))
    parts.append("time: " + " ".join(f"{phase} {100 * share:.0f}%" for phase, share in split.items()))
    return "  ".join(parts)


def diagnostics(prev: Snapshot, now: Snapshot, *, planner: bool, q_bound: float | None = None) -> tuple[str, ...]:
    """The status line's learning diagnostics of the window from `prev` to `now`: the mean return of the training
    episodes that ended in it (if any), with a planner the mean H of its stored planner options and the run's
    largest ("H -" if none), and the critics' mean Q beside the task's bound `q_bound` (`TrainConfig.q_bound`)."""
    parts = []
    episodes = now.episodes - prev.episodes
    if episodes:
        parts.append(f"return {(now.episode_return_sum - prev.episode_return_sum) / episodes:.2f}")
    if planner:
        planned = now.planner_decisions - prev.planner_decisions
        parts.append(f"H {(now.planner_steps - prev.planner_steps) / planned:.1f} (max {now.planner_steps_max})"
                     if planned else "H -")
    if math.isfinite(now.q_mean):
        parts.append(f"Q {now.q_mean:.1f}" + ("" if q_bound is None else f" (bound {q_bound:.1f})"))
    return tuple(parts)


def status_line(prev: Snapshot, now: Snapshot, *, elapsed_s: float, total_steps: int, planner: bool,
                q_bound: float | None = None) -> str:
    """The status line of the window from snapshot `prev` to `now` (`planner`: the algo has a planner; `q_bound`:
    the task's Q bound, shown beside the mean Q)."""
    window = now.clock - prev.clock
    decisions = now.decisions - prev.decisions
    episodes = now.episodes - prev.episodes
    phase_s = {phase: now.phase_s.get(phase, 0.0) - prev.phase_s.get(phase, 0.0) for phase in PHASES}
    return format_status(
        elapsed_s=elapsed_s, env_steps=now.env_steps, total_steps=total_steps,
        steps_per_s=rate(now.env_steps - prev.env_steps, window),
        success=(now.successes - prev.successes) / episodes if episodes else None,
        planner_fraction=(now.planner_decisions - prev.planner_decisions) / decisions if decisions else None,
        plans_per_s=rate(now.plans - prev.plans, window) if planner else None,
        updates=now.updates, shares=phase_shares(phase_s, window),
        extra=diagnostics(prev, now, planner=planner, q_bound=q_bound))

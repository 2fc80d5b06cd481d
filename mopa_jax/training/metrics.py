"""The training run's numbers: host counters, phase timing, the metrics.csv / TensorBoard rows, eval videos.

`Counters` are the run's running totals as the host holds them (saved in checkpoints; the device counts them in
`programs.RunStats`, which the host reads into them when it writes a row or a checkpoint); `PhaseTimer` splits
the loop's host time into `status.PHASES`; `eval_row` turns the counters, the window since the last row and an
evaluation into one metrics.csv row (a pure function); `append_csv` / `TensorBoard` write it; `EvalVideos`
records every `video_every`-th evaluation's first episode of env 0 and writes it as an MP4.
"""

from __future__ import annotations

import csv
import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from mopa_jax.training import status as status_lib

METRIC_FIELDS = ("env_steps", "wall_s", "transitions", "planner_transitions", "reused_transitions", "updates",
                 "success_rate", "return", "contact_force", "episode_length", "mp_fraction", "steps_per_s",
                 "critic_loss", "actor_loss", "alpha", "entropy", "train_success_rate", "plans", "plan_interpolated",
                 "plan_planned", "plan_goal_adjusted", "plan_failed", "plan_too_long", "contact_overflow_steps",
                 "eval_contact_overflow_steps",
                 "mean_path_len", "decisions_per_s", "time_decide", "time_planner_wait", "time_env_step", "time_update",
                 "time_eval", "time_checkpoint", "time_other", "eval_env_steps",
                 # learning diagnostics (`diagnostic_columns`, `LOSS_FIELDS`)
                 "q_mean", "target_q_mean", "direct_transitions", "direct_fraction", "planner_h_mean",
                 "planner_h_max", "train_return")
PLAN_STATUSES = ("interpolated", "planned", "goal_adjusted", "failed")  # metrics.csv's plan_* columns
# The last update chunk's metrics (`agents.sac.SACMetrics`, `agents.td3.TD3Metrics`): q_mean is the mean of both
# critics on the batch, target_q_mean the mean semi-MDP target y; compare them with config.json's
# derived.q_bound (`TrainConfig.q_bound`). TD3 has no alpha / entropy: those stay nan.
LOSS_FIELDS = ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean", "target_q_mean")


@dataclass
class Counters:
    """Host-side run counters; saved in checkpoints (`to_dict` / `from_dict`). The step and update counts are the
    device `RunStats` as last read; the plan counts and `next_eval` / `next_ckpt` / `wall_s` are the host's own."""

    env_steps: int = 0
    transitions: int = 0
    planner_transitions: int = 0
    reused_transitions: int = 0
    updates: int = 0
    update_debt: float = 0.0
    next_eval: int = 0
    next_ckpt: int = 0
    wall_s: float = 0.0
    plan_status: Counter = field(default_factory=Counter)
    plans_too_long: int = 0
    contact_overflow_steps: int = 0
    path_len_sum: int = 0
    episodes: int = 0  # training episodes finished
    successes: int = 0  # of which succeeded
    planner_steps: int = 0  # sum of H over the stored planner options
    planner_steps_max: int = 0  # their largest H
    episode_return_sum: float = 0.0  # summed returns of the finished training episodes

    @property
    def decisions(self) -> int:
        """Policy decisions finished: stored transitions that are not reused segments."""
        return self.transitions - self.reused_transitions

    @property
    def plans(self) -> int:
        """Planner results received."""
        return sum(self.plan_status.values())

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["plan_status"] = dict(self.plan_status)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Counters":
        """The counters of `to_dict`'s dict; fields it lacks (a checkpoint of an older version) start at 0."""
        d = dict(d)
        d["plan_status"] = Counter(d.get("plan_status", {}))
        return cls(**d)


class PhaseTimer:
    """Host seconds per loop phase (`status.PHASES`): `window` since the last metrics row, `total` since the
    timer was made (the status line's windows). Device work that was only dispatched is counted where the
    host next waits for it."""

    def __init__(self) -> None:
        self.window: Counter = Counter()
        self.total: Counter = Counter()
        self._tick = time.perf_counter()

    def start(self) -> None:
        """Start timing from now (the top of a loop iteration)."""
        self._tick = time.perf_counter()

    def lap(self, phase: str) -> None:
        """Add the host time since the last `start` / `lap` to `phase`."""
        now = time.perf_counter()
        self.window[phase] += now - self._tick
        self.total[phase] += now - self._tick
        self._tick = now


@dataclass(frozen=True)
class Window:
    """Where the window of the next metrics row started: wall clock, env steps, decisions, training episodes (and
    their returns) and the planner options (and their H)."""

    clock: float
    env_steps: int
    decisions: int
    episodes: int = 0
    successes: int = 0
    planner_transitions: int = 0
    planner_steps: int = 0
    episode_return_sum: float = 0.0

    @classmethod
    def now(cls, counters: Counters) -> "Window":
        return cls(time.time(), counters.env_steps, counters.decisions, counters.episodes, counters.successes,
                   counters.planner_transitions, counters.planner_steps, counters.episode_return_sum)


def eval_row(counters: Counters, evaluation: Mapping[str, float], *, now: float, start_wall: float,
             window: Window, timing: Mapping[str, float], last_metrics: Any) -> dict:
    """One metrics.csv row (`METRIC_FIELDS`): `counters` after the window that began at `window` and ends at
    wall clock `now` (the run started at `start_wall`), the `evaluation` metrics (`Evaluator.run`; {} when they
    come later, `train.Trainer` merges them), the window's host seconds per phase `timing` and the last update
    chunk's metrics (None or nan before the first update: the losses are nan). The rate and the time split are over
    the window's wall clock, evaluations and checkpoints in it included. The training success rate is the window's
    finished episodes'."""
    status, plans = counters.plan_status, counters.plans
    row = {"env_steps": counters.env_steps, "wall_s": round(now - start_wall, 2),
           "transitions": counters.transitions, "planner_transitions": counters.planner_transitions,
           "reused_transitions": counters.reused_transitions, "updates": counters.updates, **evaluation,
           "steps_per_s": round(status_lib.rate(counters.env_steps - window.env_steps, now - window.clock), 1),
           "train_success_rate": _ratio(counters.successes - window.successes, counters.episodes - window.episodes),
           "plans": plans, "mean_path_len": counters.path_len_sum / plans if plans else 0.0}
    for s in PLAN_STATUSES:
        row[f"plan_{s}"] = status.get(s, 0)
    row["plan_too_long"] = counters.plans_too_long
    row["contact_overflow_steps"] = counters.contact_overflow_steps
    # Time split of the window's wall clock since the last row (its evaluations and checkpoints included), as the
    # status line's: the phases, and the rest as "other".
    shares = status_lib.phase_shares(timing, now - window.clock)
    for phase, share in shares.items():
        row[f"time_{phase}"] = round(share, 4)
    row["time_other"] = round(max(0.0, 1.0 - sum(shares.values())), 4)
    row["decisions_per_s"] = round(status_lib.rate(counters.decisions - window.decisions, now - window.clock), 1)
    for name in LOSS_FIELDS:
        row[name] = float(getattr(last_metrics, name, float("nan"))) if last_metrics is not None else float("nan")
    row.update(diagnostic_columns(counters, window))
    return row


def diagnostic_columns(counters: Counters, window: Window) -> dict[str, float]:
    """The training side's learning diagnostics of a metrics.csv row (the window from `window` to `counters`).

    - direct_transitions: stored direct decisions so far (planner_transitions and reused_transitions are the
      other two kinds; the three sum to transitions).
    - direct_fraction: the window's share of decisions executed directly (1 - the share sent to the planner).
    - planner_h_mean: the window's mean H (env steps) of the stored planner options (a failed plan: H = 1);
      planner_h_max: the largest H of the run so far.
    - train_return: the mean return of the training episodes that ended in the window.
    Like train_success_rate, a column whose window holds none of what it averages (no decision, no planner
    option, no ended episode: with 1,024 envs and a 250-step horizon no episode ends in the first ~256k env
    steps unless it succeeds) is nan, written "nan".
    """
    decisions = counters.decisions - window.decisions
    planned = counters.planner_transitions - window.planner_transitions
    return {"direct_transitions": counters.decisions - counters.planner_transitions,
            "direct_fraction": _ratio(decisions - planned, decisions),
            "planner_h_mean": _ratio(counters.planner_steps - window.planner_steps, planned),
            "planner_h_max": counters.planner_steps_max if counters.planner_transitions else float("nan"),
            "train_return": _ratio(counters.episode_return_sum - window.episode_return_sum,
                                   counters.episodes - window.episodes)}


def _ratio(part: int, whole: int) -> float:
    return part / whole if whole else float("nan")


def append_csv(path: Path, row: dict) -> None:
    """Append `row` to the metrics CSV at `path` (`METRIC_FIELDS`; the header first if the file is new)."""
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


class TensorBoard:
    """TensorBoard scalars via tensorboardX (skipped with a note if it is not installed)."""

    def __init__(self, log_dir: Path):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:  # pragma: no cover - tensorboardx is a dependency
            self._w = None
            return
        self._w = SummaryWriter(str(log_dir / "tb"))

    def write(self, row: dict) -> None:
        if self._w is None:
            return
        for k, v in row.items():
            if k != "env_steps" and isinstance(v, (int, float)) and math.isfinite(v):
                self._w.add_scalar(k, v, row["env_steps"])
        self._w.flush()

    def close(self) -> None:
        if self._w is not None:
            self._w.close()


class EvalVideos:
    """`--video-every K`: an `EpisodeRecorder` for every K-th evaluation, written to
    `<log_dir>/videos/eval_<env_steps>.mp4`; off for the rest of the run once rendering turns out unavailable."""

    def __init__(self, env, log_dir: Path, every: int, eval_interval: int):
        self.env, self.log_dir, self.every, self.eval_interval = env, Path(log_dir), every, eval_interval
        self.off = False  # set when no headless GL backend exists: later eval videos are skipped

    def recorder(self, next_eval: int):
        """An `EpisodeRecorder` if the eval due at `next_eval` env steps is a K-th one (and rendering works),
        else None."""
        if not self.every or self.off or (next_eval // self.eval_interval) % self.every:
            return None
        from mopa_jax.training.video import EpisodeRecorder

        return EpisodeRecorder()

    def write(self, recorder, env_steps: int) -> None:
        """Write the recorded eval episode of the eval at `env_steps`."""
        from mopa_jax.envs.render import RenderUnavailable
        from mopa_jax.training.video import write_video

        try:
            write_video(self.env, recorder, self.log_dir / "videos" / f"eval_{env_steps:09d}.mp4")
        except RenderUnavailable as err:
            self.off = True
            print(f"--video-every: eval videos skipped, {err}", file=sys.stderr)

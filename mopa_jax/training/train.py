"""Train MoPA-SAC (or a baseline): `python -m mopa_jax.train --env push2d`; continue a stopped run with
`python -m mopa_jax.train --log-dir DIR --resume` (its saved config, `train_config.resume_config`).

The loop (paper Alg. 1): `decide` on the device -> planner requests to the host `PlannerPool` (async) -> finished
plans back to the device -> `advance` one env step for every executing env -> insert the transitions into the
replay -> the SAC updates the stored transitions pay for. One gradient update per stored transition after
`start_steps` random warm-up transitions, as the original (clvrai/mopa-rl, `rl/trainer.py`). In the reproducible
mode (`--reproducible`, the default when JAX runs on the CPU) the plans come back at the iteration that asked for
them and the planner counts its iterations instead of timing them, so a seed gives one run (docs/ARCHITECTURE.md,
Reproducible runs); `--no-reproducible` (the default on a GPU) installs plans as they finish.

Device reads: the run's statistics (env steps, stored transitions, episodes, updates, "every loss finite") are
counted on the device (`programs.RunStats`) and the update debt is paid there (`programs.pay_debt`, one compiled
call per iteration), so a MoPA iteration makes exactly one blocking device-to-host read, the planner requests
(with the "finite" flag beside them), plus one upload of the finished plans, and a baseline iteration makes none.
The host counts the env steps it schedules itself (every env not waiting for a plan steps) and reads the
statistics only when it writes a metrics row, a status line or a checkpoint; a non-finite loss stops a baseline
run at the next of those (a MoPA run at the next iteration), with a checkpoint.

Evaluation protocol (differs from the original): every `eval_interval` env steps (default 10,000) the
trainer evaluates the agent on `eval_episodes` (default 8) fresh episodes, the first episode of each env, and logs
their mean success rate, return, length, contact force and planner fraction. The original evaluated 1 episode
every 10,000 *updates* (= stored transitions, which include reused segments); MoPA scripts evaluate the
stochastic policy in both. More episodes per point give smoother curves; counting env steps matches the
paper's x axis. The agents of up to `eval_batch` evaluation points (default: as many as fit in `num_envs` envs at
`eval_episodes` each) are evaluated together in one batch (`evaluator.Evaluator.run_many`): the point's
metrics.csv row (its counters, rates and losses as they were at the point) is written once its batch has run,
when the batch is full, before a checkpoint and at the end. The agent of the evaluation whose success rate beat
every earlier one is kept in the log dir's `best/` (agent only), for `evaluate --checkpoint DIR/best`.
`checkpoint/` and `best/` keep their last `keep_checkpoints` checkpoints (`checkpoint.save`); `--resume`
restores the newest readable one, with one line if that is not the newest (`run_dir.fallback_line`). `main` owns
the log dir while it runs (`run_dir.claim`).

Plan delivery (`planner_link.pack_plans`): a failed plan becomes the hold path [start, start] (length 0 to
`receive_plans`, which also holds the gripper). The path buffer (`TrainConfig.path_buffer_len`) is by
default the horizon, so no plan is cut where it matters: a longer plan runs until the time limit ends the
episode, as in the original (an env cannot pass waypoint `horizon`). With a smaller `--max-path-len` such a
plan fails instead of being cut. Either way it is counted as `plan_too_long` in metrics.csv.

The parts, each below this module: `programs.device_steps` compiles a config's steps (`DeviceSteps`) and counts
on the device; `collect` is one decide -> plan -> advance iteration on them; `planner_link.PlannerLink` is the
planner round trip; `evaluator.Evaluator` plays the evaluation episodes; `metrics` holds the counters, the rows,
CSV / TensorBoard and the eval videos; `run_dir` checks the log dir and locks it. `Trainer` builds them and runs the
loop.

Every `--algo` (`train_config.ALGORITHMS`) runs this same loop: the algo picks the agent (SAC or TD3) and the
action mode (`action_modes`, held by the collector's `RolloutSpec`); a mode without the planner gets no pool.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import jax

import mopa_jax
from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax.training import collect
from mopa_jax import parallel
from mopa_jax.training import status as status_lib
from mopa_jax.training.evaluator import Evaluator
from mopa_jax.training.metrics import Counters, EvalVideos, PhaseTimer, TensorBoard, Window, append_csv, eval_row
from mopa_jax.training.planner_link import TRAIN_ID_OFFSET, Lane, PlannerLink, start_pool
from mopa_jax.training import programs
from mopa_jax.training.programs import TrainState
from mopa_jax.training.run_dir import TrainingError, fallback_line, prepare_log_dir, release
from mopa_jax.training.train_config import TrainConfig, resolve_config

AGENT_KEY = "agent"  # the agent state's key in the checkpoint tree
BEST_DIR = "best"  # the log dir's folder holding the agent of the best evaluation so far (agent only, no replay)


@dataclass
class RunLog:
    """The host's state of one `Trainer.run`: counters (the device statistics as last read, plus the host's own),
    the planner lane, the windows of the rows and status lines."""

    counters: Counters
    lane: Lane  # the training rollout's planner requests
    start_wall: float  # wall clock of the run's start (continued across --resume)
    deadline: float = math.inf  # wall clock of --max-minutes
    window: Window | None = None  # start of the next metrics row's window
    status_prev: status_lib.Snapshot | None = None
    status_last: float | None = None  # `perf_counter` of the last status line
    losses: Any = None  # the last update chunk's metrics, as last read
    finite: bool = True  # every loss finite, as last read
    saved_at: int = -1  # env step of the last checkpoint written (nothing changes between iterations)
    best_success: float = -math.inf  # eval success of the agent in BEST_DIR
    pending: list["PendingEval"] = field(default_factory=list)  # evaluation points waiting for their batch


@dataclass(frozen=True)
class PendingEval:
    """An evaluation point whose episodes have not run yet: its metrics row without the evaluation's columns, its
    agent (on the device), the counters to save with it in `best/` and the eval's index for `--video-every`."""

    row: dict
    agent: Any
    counters: dict
    next_eval: int


class Trainer:
    """Builds the device steps, planner pool and evaluator of a `TrainConfig`, and runs the loop.

    Attributes: `config`; `device_steps` (`programs.DeviceSteps`); `link` (`PlannerLink`, None without a planner or
    pool); `evaluator`; `pool`; `timer`.
    """

    def __init__(self, config: TrainConfig, planner_pool: bool = True, num_devices: int | None = None):
        """Build the steps of `config` (`programs.device_steps`: shared with earlier Trainers of the same shapes in
        this process); `planner_pool=False` starts no planner workers (for inspecting shapes or restoring a
        checkpoint; `run` then cannot plan); `num_devices`: the device count already resolved for `config`
        (`parallel.resolve_devices`, as `main` does), or None to resolve it there."""
        self.config = config
        self.device_steps = device_steps = programs.device_steps(config, num_devices)
        self.timer = PhaseTimer()  # host seconds per loop phase: since the last eval row, and in all
        self.videos = EvalVideos(device_steps.env, Path(config.log_dir), config.video_every, config.eval_interval)
        self.pool = None
        self.link: PlannerLink | None = None
        if device_steps.spec.mode.uses_planner and planner_pool:
            self.pool = start_pool(config, device_steps.env)
            self.link = PlannerLink(self.pool, device_steps.decide.receive, device_steps.spec.max_path_len,
                                    device_steps.env.horizon, device_steps.env.dof,
                                    wait_s=5.0 * config.planner.time_limit + 5.0,
                                    ordered=config.is_reproducible)
        self.evaluator = Evaluator(device_steps, self.link, config.eval_envs or config.num_envs, config.eval_episodes,
                                   config.eval_batch)

    def run(self) -> Path:
        """Train until `total_steps` env steps (or Ctrl-C / `max_minutes`); returns the log dir."""
        cfg = self.config
        if self.device_steps.spec.mode.uses_planner and self.pool is None:
            raise RuntimeError(f"{cfg.algo} needs the planner pool: build the Trainer with planner_pool=True")
        log_dir = Path(cfg.log_dir)
        ckpt_dir = log_dir / "checkpoint"
        state, log = self.start(ckpt_dir)
        out_of_time = False
        with contextlib.closing(TensorBoard(log_dir)) as writer, _sigint_flag() as interrupted, \
                contextlib.closing(_progress(cfg.steps, log.counters.env_steps, cfg.progress)) as bar:
            self._open_windows(state, log)
            while log.counters.env_steps < cfg.steps and not interrupted["set"]:
                if time.time() >= log.deadline:
                    out_of_time = True
                    break
                # decide -> plan -> advance -> store -> update, once or (no planner) K times in one call
                state, stepped = self.next_iterations(state, log, ckpt_dir)
                bar.update(_bar_steps(bar, stepped, cfg.steps))
                if self._eval_due(log):
                    state = self._eval_point(state, log, ckpt_dir, writer, bar)
                if log.counters.env_steps >= log.counters.next_ckpt:
                    state = self._run_evals(state, log, writer, bar)
                    self._save(ckpt_dir, state, log)
                    log.counters.next_ckpt += cfg.ckpt_interval
                if status_lib.due(time.perf_counter(), log.status_last, cfg.status_interval_s):
                    self._status(state, log, ckpt_dir, bar)
            state = self._run_evals(state, log, writer, bar)  # Ctrl-C: the points taken so far
        if log.saved_at != log.counters.env_steps:  # else the loop's last checkpoint holds this very state
            self._save(ckpt_dir, state, log)
        env_steps = log.counters.env_steps
        if out_of_time:
            print(f"--max-minutes {cfg.max_minutes} reached at env step {env_steps}; checkpoint saved in {ckpt_dir}; "
                  f"continue with --resume", file=sys.stderr)
        if interrupted["set"]:
            print(f"interrupted at env step {env_steps}; checkpoint saved in {ckpt_dir}; continue with --resume",
                  file=sys.stderr)
        return log_dir

    def start(self, ckpt_dir: Path) -> tuple[TrainState, RunLog]:
        """A fresh agent, replay and rollout, or with `resume` the checkpoint's agent, replay, key and counters."""
        cfg, device_steps = self.config, self.device_steps
        key = jax.random.PRNGKey(cfg.seed)
        key, agent_key, roll_key = jax.random.split(key, 3)
        agent = jax.device_put(device_steps.init_agent(agent_key), device_steps.shardings.replicated)
        replay = device_steps.init_replay()
        counters = Counters(next_eval=cfg.eval_interval, next_ckpt=cfg.ckpt_interval)
        if cfg.resume:
            try:  # the newest checkpoint that can be read, with one line if that is not the newest
                restored = ckpt_lib.load(ckpt_dir, {AGENT_KEY: agent, "replay": replay, "key": key})
                counters = Counters.from_dict(restored.meta["counters"])
            except ckpt_lib.CheckpointError as err:
                raise TrainingError(f"--resume: {err}") from err
            except (KeyError, TypeError) as err:  # counters of another version
                raise TrainingError(f"--resume: the counters in {ckpt_dir / 'meta.json'} do not fit this version "
                                    f"({err!r})") from err
            if restored.skipped:
                print(f"warning: {fallback_line('--resume', restored)}", file=sys.stderr)
            agent, replay, key = restored.tree[AGENT_KEY], restored.tree["replay"], restored.tree["key"]
            agent = jax.device_put(agent, device_steps.shardings.replicated)
            replay = jax.device_put(replay, device_steps.shardings.replay)
        rs = device_steps.init_rollout(roll_key if not cfg.resume else jax.random.fold_in(key, 1))
        stats = device_steps.init_stats(counters, cfg.start_steps, cfg.updates_per_transition)
        # The wall clock continues across --resume, and so does the best evaluation.
        return (TrainState(agent=agent, replay=replay, rs=rs, stats=stats, key=key),
                RunLog(counters=counters, lane=Lane(TRAIN_ID_OFFSET), start_wall=time.time() - counters.wall_s,
                       best_success=best_success(Path(cfg.log_dir)) if cfg.resume else -math.inf))

    def host_iteration(self, state: TrainState, log: RunLog, ckpt_dir: Path) -> tuple[TrainState, int]:
        """One loop iteration on the training lane, each step called from the host: decide (uniform random actions
        while `RunStats.warmup`) -> plan -> advance with the replay insert -> the updates the debt pays for. Reads
        nothing back but, with a planner, the requests and the "finite" flag (a non-finite loss stops the run here).
        Returns the new state and the env steps it took."""
        device_steps, timer = self.device_steps, self.timer
        key, k_decide, k_advance, k_update = jax.random.split(state.key, 4)
        timer.start()
        rs, requests = collect.decide(device_steps, state.rs, state.agent.policy_params, k_decide, state.stats.warmup)
        rs, finite = collect.plan(self.link, log.lane, rs, requests, log.counters, timer, read_with=state.stats.finite)
        if finite is not None and not finite:
            self._stop_non_finite(ckpt_dir, state, log)
        stepped = self.config.num_envs - len(log.lane.waiting)  # every env not waiting for a plan steps
        rs, replay, stats, _ = collect.advance_and_store(device_steps, rs, state.replay, state.stats, k_advance)
        self._profile_lap("env_step", rs)
        agent, stats = device_steps.learn.pay_debt(state.agent, replay, stats, k_update)
        self._profile_lap("update", stats)
        log.counters.env_steps += stepped
        return TrainState(agent=agent, replay=replay, rs=rs, stats=stats, key=key), stepped

    def next_iterations(self, state: TrainState, log: RunLog, ckpt_dir: Path) -> tuple[TrainState, int]:
        """`iterations_per_call` iterations in one compiled call (no planner) if no row, checkpoint or end falls
        inside them, else one `host_iteration`; returns the new state and the env steps taken."""
        cfg, c = self.config, log.counters
        k = cfg.iterations_per_call
        if self.link is None and k > 1 and min(c.next_eval, c.next_ckpt, cfg.steps) - c.env_steps >= k * cfg.num_envs:
            self.timer.start()
            state = self.device_steps.learn.run_iterations(state, k)
            self._profile_lap("env_step", state)
            c.env_steps += k * cfg.num_envs  # every env steps in every iteration without a planner
            return state, k * cfg.num_envs
        return self.host_iteration(state, log, ckpt_dir)

    def _profile_lap(self, phase: str, result: Any) -> None:
        """Lap `phase`; with `--profile` after waiting for `result` (no read), so the split is exact."""
        if self.config.profile:
            jax.block_until_ready(result)
        self.timer.lap(phase)

    def read_stats_or_stop(self, ckpt_dir: Path, state: TrainState, log: RunLog) -> None:
        """`read_stats` (a row's or a status line's one read); a non-finite loss stops the run with a checkpoint."""
        self.read_stats(state, log)
        if not bool(log.finite):
            self._stop_non_finite(ckpt_dir, state, log)

    def read_stats(self, state: TrainState, log: RunLog) -> None:
        """Read the device statistics (`RunStats`) into `log`: its counters, last losses and "finite" flag."""
        stats = jax.device_get(state.stats)
        scheduled = log.counters.env_steps
        stats.to_counters(log.counters)
        assert log.counters.env_steps == scheduled, (log.counters.env_steps, scheduled)  # the host's own count
        log.losses, log.finite = stats.losses, stats.finite

    def _stop_non_finite(self, ckpt_dir: Path, state: TrainState, log: RunLog) -> None:
        self._save(ckpt_dir, state, log)
        c = log.counters
        raise TrainingError(f"non-finite SAC loss at env step {c.env_steps} (update {c.updates}); checkpoint saved "
                            f"in {ckpt_dir}")

    def _open_windows(self, state: TrainState, log: RunLog) -> None:
        """Start the metrics row's window, the `max_minutes` clock and the status line's window: now."""
        log.window = Window.now(log.counters)
        log.deadline = time.time() + 60 * self.config.max_minutes if self.config.max_minutes else math.inf
        log.status_prev = _snapshot(log, self.timer)

    def _eval_due(self, log: RunLog) -> bool:
        """An eval row is due every `eval_interval` env steps, at the end and when the time budget is spent."""
        env_steps = log.counters.env_steps
        return env_steps >= log.counters.next_eval or env_steps >= self.config.steps or time.time() >= log.deadline

    def _eval_point(self, state: TrainState, log: RunLog, ckpt_dir: Path, writer: TensorBoard, bar) -> TrainState:
        """Take an evaluation point: the window's metrics row and the agent wait in `log.pending`; the evaluation
        batch runs (`_run_evals`) once it is full, and at the run's last point."""
        self.read_stats_or_stop(ckpt_dir, state, log)
        row = eval_row(log.counters, {}, now=time.time(), start_wall=log.start_wall, window=log.window,
                       timing=self.timer.window, last_metrics=log.losses)
        self.timer.window.clear()
        log.window = Window.now(log.counters)
        log.pending.append(PendingEval(row=row, agent=state.agent, counters=log.counters.to_dict(),
                                       next_eval=log.counters.next_eval))
        log.counters.next_eval += self.config.eval_interval
        last = log.counters.env_steps >= self.config.steps or time.time() >= log.deadline
        if len(log.pending) >= self.evaluator.policies or last:
            state = self._run_evals(state, log, writer, bar)
        return state

    def _run_evals(self, state: TrainState, log: RunLog, writer: TensorBoard, bar) -> TrainState:
        """Evaluate the pending points' agents in one batch (with a video of the first one due every `video_every`
        evaluations), then write their metrics rows in order and keep a new best agent in `best/`."""
        if not log.pending:
            return state
        pending, log.pending = log.pending, []
        self.timer.start()
        key, k = jax.random.split(state.key)
        recorders = [self.videos.recorder(p.next_eval) for p in pending]
        video = next((i for i, r in enumerate(recorders) if r is not None), None)
        recorder = None
        if video is not None:
            recorder = recorders[video]
            recorder.index = video * min(self.config.eval_episodes, self.evaluator.num_envs)  # its policy's first env
        results = self.evaluator.run_many([p.agent for p in pending], k, on_step=recorder)
        if recorder is not None:
            self.videos.write(recorder, pending[video].row["env_steps"])
        self.timer.lap("eval")
        for p, ev in zip(pending, results):
            row = {**p.row, **ev}
            append_csv(Path(self.config.log_dir) / "metrics.csv", row)
            writer.write(row)
            if row["success_rate"] > log.best_success:
                self._save_best(p, log, row["success_rate"])
            bar.set_postfix(success=f"{row['success_rate']:.2f}", sps=f"{row['steps_per_s']:.0f}")
        return state.replace(key=key)

    def _status(self, state: TrainState, log: RunLog, ckpt_dir: Path, bar) -> None:
        """Print the status line of the window since the last one."""
        self.read_stats_or_stop(ckpt_dir, state, log)
        now = _snapshot(log, self.timer)
        _print_status(bar, self.config.progress, status_lib.status_line(
            log.status_prev, now, elapsed_s=time.time() - log.start_wall, total_steps=self.config.steps,
            planner=self.device_steps.spec.mode.uses_planner, q_bound=self.config.q_bound))
        log.status_prev, log.status_last = now, now.clock

    def _save(self, ckpt_dir: Path, state: TrainState, log: RunLog) -> None:
        self.timer.start()
        self.read_stats(state, log)
        log.counters.wall_s = time.time() - log.start_wall
        log.saved_at = log.counters.env_steps
        ckpt_lib.save(ckpt_dir, {AGENT_KEY: state.agent, "replay": state.replay, "key": state.key},
                      meta=self._meta(log.counters.to_dict()), keep=self.config.keep_checkpoints)
        self.timer.lap("checkpoint")

    def _save_best(self, point: PendingEval, log: RunLog, success: float) -> None:
        """Keep the agent of evaluation `point` in BEST_DIR, with its counters: its success beat every earlier one
        of the run."""
        log.best_success = success
        ckpt_lib.save(Path(self.config.log_dir) / BEST_DIR, {AGENT_KEY: point.agent},
                      meta=self._meta(point.counters, best={"env_steps": point.row["env_steps"],
                                                            "success_rate": success}),
                      keep=self.config.keep_checkpoints)

    def _meta(self, counters: dict, **extra: Any) -> dict:
        """A checkpoint's meta: the run's `counters` (`Counters.to_dict`) and config (plus `extra`)."""
        return {"counters": counters, "config": json.loads(self.config.to_json()), **extra}

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
            self.link = None


def best_success(log_dir: Path) -> float:
    """The eval success of the agent kept in `log_dir`/BEST_DIR (-inf if none is kept)."""
    if not ckpt_lib.exists(log_dir / BEST_DIR):
        return -math.inf
    return float(ckpt_lib.read_meta(log_dir / BEST_DIR).get("best", {}).get("success_rate", -math.inf))


def _snapshot(log: RunLog, timer: PhaseTimer) -> status_lib.Snapshot:
    """The status line's snapshot of the run's counters (as last read) and `timer`'s phase totals."""
    c = log.counters
    return status_lib.Snapshot(clock=time.perf_counter(), env_steps=c.env_steps, updates=c.updates,
                               decisions=c.decisions, planner_decisions=c.planner_transitions, plans=c.plans,
                               episodes=c.episodes, successes=c.successes, phase_s=dict(timer.total),
                               planner_steps=c.planner_steps, planner_steps_max=c.planner_steps_max,
                               episode_return_sum=c.episode_return_sum,
                               q_mean=float(getattr(log.losses, "q_mean", math.nan)))


@contextlib.contextmanager
def _sigint_flag() -> Iterator[dict]:
    """Inside the block Ctrl-C (SIGINT) sets the yielded `{"set": bool}` instead of raising: the loop stops
    after its iteration and saves a checkpoint."""
    flag = {"set": False}

    def on_sigint(signum, frame):
        flag["set"] = True

    old_handler = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, old_handler)


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", disable=not enabled, dynamic_ncols=True,
                mininterval=2.0, file=sys.stderr)


def _print_status(bar, progress: bool, line: str) -> None:
    """Print a status line to stdout: through tqdm (above the progress bar, which it redraws) when the bar is
    shown, else plainly; flushed either way, so a piped or redirected log shows it at once."""
    if progress:
        bar.write(line, file=sys.stdout)
    else:
        print(line)
    sys.stdout.flush()


def _bar_steps(bar, env_steps: int, total: int) -> int:
    """The part of `env_steps` new env steps that keeps the bar at or below `total`: tqdm stops showing the total
    (and the percentage) once its count passes it, as the last iteration of `num_envs` steps may."""
    return max(0, min(env_steps, total - bar.n))


def main(argv: list[str] | None = None) -> int:
    mopa_jax.enable_compilation_cache()
    try:
        config = resolve_config(sys.argv[1:] if argv is None else argv)
        # The device count, resolved once: a bad one is refused before the log dir is claimed, and the steps'
        # build takes it from here (`Trainer(num_devices=...)`).
        num_devices = parallel.resolve_devices(config.devices, config.num_envs, config.sac.batch_size,
                                               config.replay_capacity)
        config = prepare_log_dir(config)  # from here on this process owns the log dir (released below)
    except (ValueError, TrainingError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        return _train(config, num_devices)
    finally:
        release(config.log_dir)


def _train(config: TrainConfig, num_devices: int) -> int:
    """`main` in the log dir it owns: train, print the last row; the exit code."""
    start = ckpt_lib.read_meta(Path(config.log_dir) / "checkpoint")["counters"]["env_steps"] if config.resume else 0
    where = f"at env step {start} of {config.steps}" if config.resume else f"for {config.steps} env steps"
    print(f"{'resuming' if config.resume else 'training'} {config.algo} on {config.env} {where} with "
          f"{config.num_envs} envs on {num_devices} {jax.devices()[0].platform} device(s); logs in {config.log_dir}",
          file=sys.stderr)
    trainer = None
    try:
        trainer = Trainer(config, num_devices=num_devices)
        trainer.run()
    except TrainingError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C outside the loop's handler: while starting up (compiling) or saving
        print(f"interrupted outside the training loop (starting up or saving); {Path(config.log_dir) / 'checkpoint'} "
              f"keeps the last checkpoint, if there is one", file=sys.stderr)
        return 130
    finally:
        if trainer is not None:
            trainer.close()
    rows = list(csv.DictReader((Path(config.log_dir) / "metrics.csv").open()))
    if rows:
        last = rows[-1]
        print(f"done: {last['env_steps']} env steps in {last['wall_s']} s; eval success {last['success_rate']}, "
              f"return {float(last['return']):.2f}, planner fraction {float(last['mp_fraction']):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

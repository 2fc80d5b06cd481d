"""Train MoPA-SAC (or the SAC baseline): `python -m mopa_jax.train --env push2d`; continue a stopped run
with `python -m mopa_jax.train --log-dir DIR --resume` (its saved config, `train_config.resume_config`).

The loop (DESIGN.md): `decide` on the device -> planner requests to the host `PlannerPool` (async)
-> finished plans back to the device -> `advance` one env step for every executing env -> insert the
transitions into the replay -> SAC updates (`lax.scan` chunks) while the pool plans. The host syncs
with the device once per iteration, to read the requests and the number of stored transitions.
One gradient update per stored transition after `start_steps` random warm-up transitions, as the
original (TASKS.md section 6).

Evaluation protocol (differs from the original): every `eval_interval` env steps (default 10,000) the
trainer runs `eval_episodes` (default 8) fresh episodes, the first episode of each env, and logs their
mean success rate, return, length, contact force and planner fraction. The original evaluated 1 episode
every 10,000 *updates* (= stored transitions, which include reused segments); MoPA scripts evaluate the
stochastic policy in both. More episodes per point give smoother curves; counting env steps matches the
paper's x axis.

Plan delivery (`planner_link.pack_plans`): a failed plan becomes the hold path [start, start] (length 0 to
`receive_plans`, which also holds the gripper). The path buffer (`TrainConfig.path_buffer_len`) is by
default the horizon, so no plan is cut where it matters: a longer plan runs until the time limit ends the
episode, as in the original (an env cannot pass waypoint `horizon`). With a smaller `--max-path-len` such a
plan fails instead of being cut. Either way it is counted as `plan_too_long` in metrics.csv.

The parts: `device_steps` compiles a config's steps (`DeviceSteps`); `collect.collect_step` is one
decide -> plan -> advance iteration on them; `planner_link.PlannerLink` is the planner round trip (request
ids, the stash of the other rollout's plans, packing, delivery); `evaluator.Evaluator` plays the evaluation
episodes; `metrics` holds the counters, the metrics rows, CSV / TensorBoard and the eval videos. `Trainer`
builds them and runs the loop.

Every `--algo` (`train_config.ALGORITHMS`) runs this same loop: the algo picks the agent (SAC or TD3) and
the action mode (`action_modes`, held by the collector's `RolloutSpec`); baselines have no planner pool.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

import mopa_jax
from mopa_jax import checkpoint as ckpt_lib
from mopa_jax import collect
from mopa_jax import envs
from mopa_jax import parallel
from mopa_jax import replay as replay_lib
from mopa_jax import status as status_lib
from mopa_jax.agents import AGENTS
from mopa_jax.evaluator import Evaluator
# METRIC_FIELDS, Counters, EVAL_ID_OFFSET and pack_plans are also this module's names (their old home).
from mopa_jax.metrics import (METRIC_FIELDS, Counters, EvalVideos, PhaseTimer, TensorBoard, Window, append_csv,
                              eval_row)
from mopa_jax.planner_link import EVAL_ID_OFFSET, TRAIN_ID_OFFSET, Lane, PlannerLink, pack_plans, start_pool
from mopa_jax.rollout import (RolloutSpec, compile_reset, compile_step_envs, finish_step,
                              receive_plans, rollout_of, route_decisions, sample_actions, step_targets)
from mopa_jax.train_config import FIXED_ON_RESUME, TrainConfig, fixed_on_resume, resolve_config

AGENT_KEY = "agent"  # the agent state's key in the checkpoint tree


class TrainingError(RuntimeError):
    """A run stopped on purpose (NaN losses, bad log dir)."""


# TrainConfig fields (dotted paths, `train_config.FLAG_PATHS`) that only the host loop and the planner pool read:
# two configs that differ in these alone build the same device programs (`device_steps`).
HOST_ONLY_FIELDS = ("total_steps", "seed", "log_dir", "preset.planner.workers", "preset.planner.algorithm",
                    "preset.planner.invalid_target", "preset.planner.simplify", "eval_interval", "eval_episodes",
                    "ckpt_interval", "start_steps", "updates_per_transition", "max_minutes", "resume", "progress",
                    "profile", "video_every", "status_interval_s")


@dataclass(frozen=True)
class DeviceSteps:
    """The env, agent and replay layout of a config, and its jitted device steps (`device_steps`).

    `sample_actions` -> `route` is `rollout.decide`; `step_targets` -> `step_envs` -> `finish_and_store` is
    `rollout.advance` plus the replay insert; `receive` installs planner paths; `update` runs
    `update_chunk` agent updates in one `lax.scan`.
    """

    env: envs.Env
    spec: RolloutSpec
    networks: Any  # the agent's (`agents.Agent.make_networks`)
    agent_config: Any  # the agent's config (`agents.Agent.make_config`): SACConfig or TD3Config
    buffer: replay_lib.ReplayBuffer
    mesh: jax.sharding.Mesh
    replicated: jax.sharding.Sharding
    replay_sharding: Any  # a pytree of shardings shaped like the replay
    init_agent: Callable[[jax.Array], Any]
    eval_deterministic: bool
    sample_actions: Callable[..., jax.Array]
    route: Callable[..., Any]
    receive: Callable[..., Any]
    step_targets: Callable[..., Any]
    step_envs: Callable[..., Any]
    finish_and_store: Callable[..., Any]
    init_rollout: Callable[[jax.Array], Any]
    init_replay: Callable[[], Any]
    update: Callable[..., Any]


_DEVICE_STEPS: "OrderedDict[tuple, DeviceSteps]" = OrderedDict()
_DEVICE_STEPS_KEPT = 64


def device_steps(config: TrainConfig) -> DeviceSteps:
    """The `DeviceSteps` of `config`, shared by every Trainer of this process whose config differs only in
    `HOST_ONLY_FIELDS`: each jitted step is traced (and compiled, or read from the persistent cache) once
    per process, not once per Trainer (tracing an MJX step alone takes 10-40 s on a 2-core CPU). The last
    `_DEVICE_STEPS_KEPT` configurations are kept."""
    key = device_key(config)
    if key not in _DEVICE_STEPS:
        _DEVICE_STEPS[key] = _build_device_steps(config)
        while len(_DEVICE_STEPS) > _DEVICE_STEPS_KEPT:
            _DEVICE_STEPS.popitem(last=False)
    _DEVICE_STEPS.move_to_end(key)
    return _DEVICE_STEPS[key]


def device_key(config: TrainConfig) -> tuple:
    """(dotted path, value) of every config field outside `HOST_ONLY_FIELDS`, nested groups field by field: the
    key of `config`'s device steps."""
    def leaves(obj: Any, prefix: str) -> list[tuple[str, Any]]:
        if not dataclasses.is_dataclass(obj):
            return [(prefix, obj)]
        return [item for f in dataclasses.fields(obj)
                for item in leaves(getattr(obj, f.name), f"{prefix}.{f.name}" if prefix else f.name)]

    return tuple((path, value) for path, value in leaves(config, "") if path not in HOST_ONLY_FIELDS)


def _build_device_steps(config: TrainConfig) -> DeviceSteps:
    preset = config.preset
    algo = config.algorithm
    task_options = {} if config.obstacles else {"obstacles": False}
    env = envs.make(config.env, **{k: getattr(preset, k) for k in preset.__dataclass_fields__}, **task_options)
    mode = algo.mode.build(env, config)
    if mode.uses_planner != algo.planner:
        raise ValueError(f"{config.algo}: its action mode {type(mode).__name__} disagrees about the planner")
    spec = RolloutSpec(mode=mode, gamma=config.sac.gamma, max_path_len=config.path_buffer_len,
                       reuse_m=preset.reuse_m if algo.planner else 0, timeout_terminal=config.timeout_terminal)
    action_size = spec.action_size
    agent = AGENTS[algo.agent]
    settings = dataclasses.asdict(getattr(config, agent.settings)) if agent.settings else {}
    agent_config = agent.make_config(config.sac, discrete_actions=mode.discrete_actions, **settings)
    networks = agent.make_networks(agent_config, env.obs_size, action_size)
    buffer = replay_lib.ReplayBuffer(capacity=config.replay_capacity, obs_size=env.obs_size, action_size=action_size)
    # Data parallelism (`parallel`): a 1-D mesh of `devices` devices (a no-op for one); the env batch and
    # the replay rows are split across it, the agent is replicated, jit partitions the steps.
    parallel.check_single_host()
    mesh = parallel.make_mesh(parallel.resolve_devices(config.devices, config.num_envs, config.sac.batch_size,
                                                       config.replay_capacity))
    init_replay_fn = functools.partial(replay_lib.init, buffer)
    # The rollout layout from the compiled reset's own abstract trace (jit keeps it for the first real call),
    # so the MJX reset is traced once per task and batch, not once more per configuration.
    reset = compile_reset(env, mesh)
    key = jax.random.PRNGKey(0)
    env_shape = jax.eval_shape(reset, jax.eval_shape(functools.partial(jax.random.split, num=config.num_envs), key))
    rs_sharding = parallel.rollout_shardings(mesh, jax.eval_shape(functools.partial(rollout_of, env, spec),
                                                                  env_shape, key))
    replay_sharding = parallel.replay_shardings(mesh, jax.eval_shape(init_replay_fn))
    replicated = parallel.replicated(mesh)
    env_split = parallel.split_leading(mesh)
    return DeviceSteps(
        env=env, spec=spec, networks=networks, agent_config=agent_config, buffer=buffer, mesh=mesh,
        replicated=replicated, replay_sharding=replay_sharding,
        init_agent=functools.partial(agent.init, config=agent_config, obs_size=env.obs_size, action_size=action_size),
        # MoPA scripts evaluate the stochastic policy, the baselines (and TD3) the deterministic one.
        eval_deterministic=not algo.planner or agent.eval_deterministic,
        # `decide` as two compiled steps: the policy sample (per sampling mode) and the routing (once).
        sample_actions=jax.jit(functools.partial(sample_actions, spec, networks),
                               static_argnames=("random_actions", "deterministic"), out_shardings=env_split),
        route=jax.jit(functools.partial(route_decisions, env, spec), out_shardings=(rs_sharding, env_split)),
        receive=jax.jit(receive_plans, out_shardings=rs_sharding),
        # `advance` as three compiled steps: the waypoint targets, the physics (`compile_step_envs`: the same
        # program for every algorithm, the tests and the benchmarks of a task) and the bookkeeping with the
        # replay insert. The replay is donated so the insert updates it in place; evaluation reuses the same
        # compiled steps with `store=False`.
        step_targets=jax.jit(functools.partial(step_targets, env, spec), out_shardings=(env_split,) * 3),
        step_envs=compile_step_envs(env, mesh),
        finish_and_store=jax.jit(functools.partial(finish_and_store, env, spec), donate_argnums=(1,),
                                 out_shardings=(rs_sharding, replay_sharding, None)),
        # `init_rollout` as the task's compiled reset (`compile_reset`: one program per task and batch, shared by
        # every algorithm, like the physics) and this configuration's rollout zeros around it.
        init_rollout=functools.partial(
            _init_rollout, reset, jax.jit(functools.partial(rollout_of, env, spec), out_shardings=rs_sharding),
            config.num_envs),
        init_replay=jax.jit(init_replay_fn, out_shardings=replay_sharding),
        update=jax.jit(functools.partial(agent.update_many, config=agent_config, num_updates=config.update_chunk,
                                         batch_sharding=env_split), out_shardings=(replicated, None)),
    )


def _init_rollout(reset: Callable[[jax.Array], Any], rollout_of_batch: Callable[..., Any], num_envs: int,
                  key: jax.Array):
    """`rollout.init_rollout` (the same keys and values) from a compiled batch reset and `rollout_of`."""
    key, reset_key = jax.random.split(key)
    return rollout_of_batch(reset(jax.random.split(reset_key, num_envs)), key)


def finish_and_store(env, spec: RolloutSpec, rs, replay, env_state, stepped, key, store):
    """`rollout.finish_step`, then the option and reused transitions into `replay` (masked by `store`)."""
    rs, out = finish_step(env, spec, rs, env_state, stepped, key)
    replay = replay_lib.insert(replay, out.option, out.option_mask & store)
    if out.reused_mask.shape[0]:
        replay = replay_lib.insert(replay, out.reused, out.reused_mask & store)
    return rs, replay, out


@dataclass
class _Run:
    """The state of one `Trainer.run` between loop iterations: device state, counters, logging windows."""

    agent: Any  # the agent state (SACState / TD3State)
    replay: Any
    key: jax.Array
    rs: Any  # the training RolloutState
    counters: Counters
    lane: Lane  # the training rollout's planner requests
    start_wall: float  # wall clock of the run's start (continued across --resume)
    deadline: float = math.inf  # wall clock of --max-minutes
    window: Window | None = None  # start of the next metrics row's window
    status_prev: status_lib.Snapshot | None = None
    status_last: float | None = None  # `perf_counter` of the last status line
    last_metrics: Any = None  # of the last update chunk
    train_success: list = field(default_factory=list)  # training episodes' successes since the last row
    episodes: int = 0  # training episodes finished since this run() started
    successes: int = 0
    saved_at: int = -1  # env step of the last checkpoint written (nothing changes between iterations)


class Trainer:
    """Builds env, agent, replay, planner pool and the jitted steps from a `TrainConfig`, and runs them."""

    def __init__(self, config: TrainConfig, planner_pool: bool = True):
        """Build the env, agent and compiled steps of `config` (`device_steps`: shared with earlier Trainers of
        the same shapes in this process); `planner_pool=False` starts no planner workers (for inspecting
        shapes or restoring a checkpoint; `run` then cannot plan)."""
        self.config = config
        steps = device_steps(config)
        self.steps = steps
        self.env, self.spec, self.networks, self.buffer = steps.env, steps.spec, steps.networks, steps.buffer
        self.agent_config, self.mesh = steps.agent_config, steps.mesh
        self._init_agent, self._eval_deterministic = steps.init_agent, steps.eval_deterministic
        self._replicated, self._replay_sharding = steps.replicated, steps.replay_sharding
        self._sample_actions, self._route, self._receive = steps.sample_actions, steps.route, steps.receive
        self._step_targets, self._step_envs = steps.step_targets, steps.step_envs
        self._finish_and_store = steps.finish_and_store
        self._init_rollout, self._init_replay, self._update = steps.init_rollout, steps.init_replay, steps.update
        self.timer = PhaseTimer()  # host seconds per loop phase: since the last eval row, and in all
        self.videos = EvalVideos(self.env, Path(config.log_dir), config.video_every, config.eval_interval)
        self.pool = None
        self.link: PlannerLink | None = None
        if config.algorithm.planner and planner_pool:
            self.pool = start_pool(config, self.env)
            self.link = PlannerLink(self.pool, self._receive, self.spec.max_path_len, self.env.horizon, self.env.dof,
                                    wait_s=5.0 * config.planner.time_limit + 5.0)

    # ---- the collector's steps (`collect`), under the names the tests use -----------------------------
    def _decide(self, rs, policy_params, key, random_actions: bool = False, deterministic: bool = False):
        """`rollout.decide` on the device: (rollout state, planner requests)."""
        return collect.decide(self.steps, rs, policy_params, key, random_actions, deterministic)

    def _advance(self, rs, replay, key, store=True):
        """`rollout.advance` on the device, storing its transitions in `replay` unless `store` is False."""
        return collect.advance(self.steps, rs, replay, key, store)

    @property
    def _stash(self) -> dict:
        """Finished plans collected for the other rollout (train vs eval): `PlannerLink.stash`."""
        return self.link.stash

    def _deliver(self, rs, waiting: set, counters: Counters | None, block: bool, id_offset: int = TRAIN_ID_OFFSET):
        """`PlannerLink.deliver` on the lane of `id_offset` whose outstanding request ids are `waiting`."""
        if self.link is None:
            return rs
        return self.link.deliver(Lane(id_offset, waiting), rs, counters, block)

    # ---- evaluation -------------------------------------------------------------------------------
    @property
    def evaluator(self) -> Evaluator:
        """`eval_episodes` episodes on fresh envs with this trainer's steps and planner link."""
        return Evaluator(self.steps, self.link, self.config.num_envs, self.config.eval_episodes)

    def evaluate(self, agent_state, replay, key, on_step=None):
        """`Evaluator.run`: (metrics dict, replay) of `eval_episodes` episodes (the first of each env)."""
        return self.evaluator.run(agent_state, replay, key, on_step=on_step)

    # ---- the run (paper Alg. 1) -------------------------------------------------------------------
    def run(self) -> Path:
        """Train until `total_steps` env steps (or Ctrl-C / `max_minutes`); returns the log dir."""
        cfg = self.config
        if cfg.algorithm.planner and self.pool is None:
            raise RuntimeError(f"{cfg.algo} needs the planner pool: build the Trainer with planner_pool=True")
        log_dir = Path(cfg.log_dir)
        ckpt_dir = log_dir / "checkpoint"
        run = self._start(ckpt_dir)
        out_of_time = False
        with contextlib.closing(TensorBoard(log_dir)) as writer, _sigint_flag() as interrupted, \
                contextlib.closing(_progress(cfg.steps, run.counters.env_steps, cfg.progress)) as bar:
            self._open_windows(run)
            while run.counters.env_steps < cfg.steps and not interrupted["set"]:
                if time.time() >= run.deadline:
                    out_of_time = True
                    break
                out = self._collect(run)  # decide -> plan -> advance -> store
                stored = self._count(run, out, bar)
                self._train(run, stored, ckpt_dir)  # SAC updates
                if self._eval_due(run):
                    self._log_eval(run, log_dir / "metrics.csv", writer, bar)
                if run.counters.env_steps >= run.counters.next_ckpt:
                    self._save(ckpt_dir, run)
                    run.counters.next_ckpt += cfg.ckpt_interval
                if status_lib.due(time.perf_counter(), run.status_last, cfg.status_interval_s):
                    self._status(run, bar)
        if run.saved_at != run.counters.env_steps:  # else the loop's last checkpoint holds this very state
            self._save(ckpt_dir, run)
        steps = run.counters.env_steps
        if out_of_time:
            print(f"--max-minutes {cfg.max_minutes} reached at env step {steps}; checkpoint saved in {ckpt_dir}; "
                  f"continue with --resume", file=sys.stderr)
        if interrupted["set"]:
            print(f"interrupted at env step {steps}; checkpoint saved in {ckpt_dir}; continue with --resume",
                  file=sys.stderr)
        self.counters = run.counters
        return log_dir

    def _start(self, ckpt_dir: Path) -> _Run:
        """A fresh agent, replay and rollout, or with `resume` the checkpoint's agent, replay, key and counters."""
        cfg = self.config
        key = jax.random.PRNGKey(cfg.seed)
        key, agent_key, roll_key = jax.random.split(key, 3)
        agent_state = jax.device_put(self._init_agent(agent_key), self._replicated)
        replay = self._init_replay()
        counters = Counters(next_eval=cfg.eval_interval, next_ckpt=cfg.ckpt_interval)
        if cfg.resume:
            try:
                restored = ckpt_lib.load(ckpt_dir, {AGENT_KEY: agent_state, "replay": replay, "key": key})
                counters = Counters.from_dict(restored["meta"]["counters"])
            except ckpt_lib.CheckpointError as err:
                raise TrainingError(f"--resume: {err}") from err
            except (KeyError, TypeError) as err:  # counters of another version
                raise TrainingError(f"--resume: the counters in {ckpt_dir / 'meta.json'} do not fit this version "
                                    f"({err!r})") from err
            agent_state, replay, key = restored["tree"][AGENT_KEY], restored["tree"]["replay"], restored["tree"]["key"]
            agent_state = jax.device_put(agent_state, self._replicated)
            replay = jax.device_put(replay, self._replay_sharding)
        rs = self._init_rollout(roll_key if not cfg.resume else jax.random.fold_in(key, 1))
        # The wall clock continues across --resume.
        return _Run(agent=agent_state, replay=replay, key=key, rs=rs, counters=counters, lane=Lane(TRAIN_ID_OFFSET),
                    start_wall=time.time() - counters.wall_s)

    def _open_windows(self, run: _Run) -> None:
        """Start the metrics row's window, the `max_minutes` clock and the status line's window: now."""
        run.window = Window.now(run.counters)
        run.deadline = time.time() + 60 * self.config.max_minutes if self.config.max_minutes else math.inf
        run.status_prev = self._snapshot(run)

    def _collect(self, run: _Run):
        """One collector iteration on the training lane (`collect.collect_step`); returns its `StepOutput`.
        Uniform random actions until `start_steps` transitions are stored."""
        run.key, k_act, k_adv = jax.random.split(run.key, 3)
        self.timer.start()
        run.rs, run.replay, out = collect.collect_step(
            self.steps, self.link, run.lane, run.rs, run.replay, run.agent.policy_params, k_act, k_adv,
            random_actions=run.counters.transitions < self.config.start_steps, counters=run.counters,
            timer=self.timer)
        return out

    def _count(self, run: _Run, out, bar) -> int:
        """Read the step's small counters back (the iteration's second device sync) and add them up; returns
        the number of transitions stored."""
        small = jax.device_get((out.env_steps, out.stored, out.stored_planner, out.stored_reused,
                                out.contact_overflow, out.episodes.mask, out.episodes.success))
        self.timer.lap("env_step")
        steps, stored, stored_planner, stored_reused, overflow, ep_mask, ep_succ = small
        run.counters.add_step(steps, stored, stored_planner, stored_reused, overflow)
        finished = np.asarray(ep_succ)[np.asarray(ep_mask)].tolist()
        run.train_success.extend(finished)
        run.episodes += len(finished)
        run.successes += int(sum(finished))
        bar.update(_bar_steps(bar, int(steps), self.config.steps))
        return int(stored)

    def _train(self, run: _Run, stored: int, ckpt_dir: Path) -> None:
        """One update per stored transition after the warm-up, in fixed-size scan chunks; a non-finite loss
        stops the run with a checkpoint."""
        cfg, counters = self.config, run.counters
        if counters.transitions < cfg.start_steps or cfg.updates_per_transition <= 0:
            return
        counters.update_debt += cfg.updates_per_transition * stored
        while counters.update_debt >= cfg.update_chunk:
            run.key, k = jax.random.split(run.key)
            run.agent, run.last_metrics = self._update(run.agent, run.replay, k)
            counters.update_debt -= cfg.update_chunk
            counters.updates += cfg.update_chunk
        if cfg.profile and run.last_metrics is not None:
            jax.block_until_ready(run.last_metrics)
        self.timer.lap("update")
        if run.last_metrics is not None and not bool(run.last_metrics.finite):
            self._save(ckpt_dir, run)
            raise TrainingError(f"non-finite SAC loss at env step {counters.env_steps} (update {counters.updates}); "
                                f"checkpoint saved in {ckpt_dir}")

    def _eval_due(self, run: _Run) -> bool:
        """An eval row is due every `eval_interval` env steps, at the end and when the time budget is spent."""
        steps = run.counters.env_steps
        return steps >= run.counters.next_eval or steps >= self.config.steps or time.time() >= run.deadline

    def _log_eval(self, run: _Run, metrics_path: Path, writer: TensorBoard, bar) -> None:
        """Evaluate (with a video every `video_every`-th time) and write the metrics row of the window."""
        run.key, k = jax.random.split(run.key)
        now = time.time()
        recorder = self.videos.recorder(run.counters.next_eval)
        ev, run.replay = self.evaluate(run.agent, run.replay, k, on_step=recorder)
        if recorder is not None:
            self.videos.write(recorder, run.counters.env_steps)
        row = eval_row(run.counters, ev, now=now, start_wall=run.start_wall, window=run.window,
                       timing=self.timer.window, train_success=run.train_success, last_metrics=run.last_metrics)
        self.timer.window.clear()
        run.window, run.train_success = Window.now(run.counters), []
        append_csv(metrics_path, row)
        writer.write(row)
        bar.set_postfix(success=f"{row['success_rate']:.2f}", sps=f"{row['steps_per_s']:.0f}")
        run.counters.next_eval += self.config.eval_interval

    def _snapshot(self, run: _Run) -> status_lib.Snapshot:
        c = run.counters
        return status_lib.Snapshot(clock=time.perf_counter(), env_steps=c.env_steps, updates=c.updates,
                                   decisions=c.decisions, planner_decisions=c.planner_transitions, plans=c.plans,
                                   episodes=run.episodes, successes=run.successes, phase_s=dict(self.timer.total))

    def _status(self, run: _Run, bar) -> None:
        """Print the status line of the window since the last one."""
        now = self._snapshot(run)
        _print_status(bar, self.config.progress, status_lib.status_line(
            run.status_prev, now, elapsed_s=time.time() - run.start_wall, total_steps=self.config.steps,
            planner=self.config.algorithm.planner))
        run.status_prev, run.status_last = now, now.clock

    def _save(self, ckpt_dir: Path, run: _Run) -> None:
        run.counters.wall_s = time.time() - run.start_wall
        run.saved_at = run.counters.env_steps
        ckpt_lib.save(ckpt_dir, {AGENT_KEY: run.agent, "replay": run.replay, "key": run.key},
                      meta={"counters": run.counters.to_dict(), "config": json.loads(self.config.to_json())})

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None
            self.link = None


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


def _write_config(log_dir: Path, config: TrainConfig) -> None:
    """Write config.json (atomically: a crash mid-write leaves the old one); `resume` is saved off."""
    path = log_dir / "config.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dataclasses.replace(config, resume=False).to_json())
    os.replace(tmp, path)


def _bar_steps(bar, steps: int, total: int) -> int:
    """The part of `steps` new env steps that keeps the bar at or below `total`: tqdm stops showing the total
    (and the percentage) once its count passes it, as the last iteration of `num_envs` steps may."""
    return max(0, min(steps, total - bar.n))


def prepare_log_dir(config: TrainConfig) -> TrainConfig:
    """Check the log dir and save the resolved config as its config.json.

    A new run needs an empty (or new) log dir; `--resume` needs the run's config.json and a checkpoint that
    fits the config (the fields of `train_config.FIXED_ON_RESUME`) and is short of the env-step budget.
    Every failure is a `TrainingError` with one line naming the path.
    """
    log_dir = Path(config.log_dir)
    if log_dir.exists() and not log_dir.is_dir():
        raise TrainingError(f"log dir {log_dir} is a file, not a directory; choose another --log-dir")
    if config.resume:
        check_resumable(config)
    elif log_dir.exists() and any(log_dir.iterdir()):
        raise TrainingError(f"log dir {log_dir} already holds a run; pass --resume to continue it or choose "
                            f"another --log-dir")
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
        _write_config(log_dir, config)
    except OSError as err:
        raise TrainingError(f"cannot create or write the log dir {log_dir}: {err.strerror or err}") from err
    return config


def check_resumable(config: TrainConfig) -> dict:
    """The checkpoint meta of the run in `config.log_dir`, after checking that `config` can continue it."""
    log_dir = Path(config.log_dir)
    if not (log_dir / "config.json").is_file():
        raise TrainingError(f"--resume: no run in {log_dir} (no config.json)")
    ckpt_dir = log_dir / "checkpoint"
    if not ckpt_lib.exists(ckpt_dir):
        raise TrainingError(f"--resume: the run in {log_dir} has no checkpoint yet (it stopped before its first one); "
                            f"start a new run in another --log-dir")
    try:
        meta = ckpt_lib.read_meta(ckpt_dir)
        steps = int(meta["counters"]["env_steps"])
    except ckpt_lib.CheckpointError as err:
        raise TrainingError(f"--resume: {err}") from err
    except (KeyError, TypeError, ValueError) as err:
        raise TrainingError(f"--resume: {ckpt_dir / 'meta.json'} has no env step count ({err!r})") from err
    if isinstance(meta.get("config"), dict):  # config.json edited, or another run's checkpoint copied in
        have, want = fixed_on_resume(meta["config"]), fixed_on_resume(json.loads(config.to_json()))
        for name in FIXED_ON_RESUME:
            if have[name] != want[name]:
                raise TrainingError(f"--resume: the checkpoint in {ckpt_dir} has {name} = {have[name]}, the run's "
                                    f"config has {want[name]}")
    if steps >= config.steps:
        raise TrainingError(f"--resume: the run in {log_dir} is done ({steps} of {config.steps} env steps); pass a "
                            f"larger --total-steps to train on")
    return meta


def main(argv: list[str] | None = None) -> int:
    mopa_jax.enable_compilation_cache()
    try:
        config = resolve_config(sys.argv[1:] if argv is None else argv)
        num_devices = parallel.resolve_devices(config.devices, config.num_envs, config.sac.batch_size,
                                               config.replay_capacity)
        config = prepare_log_dir(config)
    except (ValueError, TrainingError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    start = ckpt_lib.read_meta(Path(config.log_dir) / "checkpoint")["counters"]["env_steps"] if config.resume else 0
    where = f"at env step {start} of {config.steps}" if config.resume else f"for {config.steps} env steps"
    print(f"{'resuming' if config.resume else 'training'} {config.algo} on {config.env} {where} with "
          f"{config.num_envs} envs on {num_devices} {jax.devices()[0].platform} device(s); logs in {config.log_dir}",
          file=sys.stderr)
    trainer = None
    try:
        trainer = Trainer(config)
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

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

Plan delivery (`pack_plans`): a failed plan becomes the hold path [start, start] (length 0 to
`receive_plans`, which also holds the gripper). The path buffer (`TrainConfig.path_buffer_len`) is by
default the horizon, so no plan is cut where it matters: a longer plan runs until the time limit ends the
episode, as in the original (an env cannot pass waypoint `horizon`). With a smaller `--max-path-len` such a
plan fails instead of being cut. Either way it is counted as `plan_too_long` in metrics.csv.

Every `--algo` (`train_config.ALGORITHMS`) runs this same loop: the algo picks the agent (SAC or TD3),
the action space and the collector's static switches (`RolloutSpec`); baselines have no planner pool.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import mopa_jax
from mopa_jax import checkpoint as ckpt_lib
from mopa_jax import envs
from mopa_jax import parallel
from mopa_jax import replay as replay_lib
from mopa_jax import status as status_lib
from mopa_jax.action_space import ActionSpace
from mopa_jax.agents import AGENTS
from mopa_jax.ik import IK_ACTION_RANGES, make_ik_space
from mopa_jax.rollout import (DISCRETE_SIZE, RolloutSpec, compile_step_envs, finish_step, init_rollout,
                              receive_plans, route_decisions, sample_actions, step_targets)
from mopa_jax.train_config import FIXED_ON_RESUME, TrainConfig, fixed_on_resume, resolve_config

METRIC_FIELDS = ("env_steps", "wall_s", "transitions", "planner_transitions", "reused_transitions", "updates",
                 "success_rate", "return", "contact_force", "episode_length", "mp_fraction", "steps_per_s", "critic_loss", "actor_loss", "alpha",
                 "entropy", "train_success_rate", "plans", "plan_interpolated", "plan_planned",
                 "plan_goal_adjusted", "plan_failed", "plan_too_long", "contact_overflow_steps", "mean_path_len", "decisions_per_s", "time_decide",
                 "time_planner_wait", "time_env_step", "time_update")


EVAL_ID_OFFSET = 1_000_000
AGENT_KEY = "agent"  # the agent state's key in the checkpoint tree


class TrainingError(RuntimeError):
    """A run stopped on purpose (NaN losses, bad log dir)."""


@dataclass
class Counters:
    """Host-side run counters; saved in checkpoints."""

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

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["plan_status"] = dict(self.plan_status)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Counters":
        d = dict(d)
        d["plan_status"] = Counter(d.get("plan_status", {}))
        return cls(**d)


# TrainConfig fields (dotted paths, `train_config.FLAG_PATHS`) that only the host loop and the planner pool read:
# two configs that differ in these alone build the same device programs (`device_steps`).
HOST_ONLY_FIELDS = ("total_steps", "seed", "log_dir", "planner.workers", "planner.algorithm", "planner.invalid_target",
                    "planner.simplify", "eval_interval", "eval_episodes", "ckpt_interval", "start_steps",
                    "updates_per_transition", "max_minutes", "resume", "progress", "profile", "video_every",
                    "status_interval_s")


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
    use_planner = algo.planner
    # SAC Large and the discrete variant's planner actions use the linear map u * dq_mp: that is f with
    # omega = dq_step / dq_mp.
    linear = algo.actions == "large" or algo.discrete
    space = ActionSpace(joint_dim=env.dof, gripper_dim=env.gripper_dim, dq_step=preset.dq_step,
                        dq_mp=preset.dq_mp, omega=preset.dq_step / preset.dq_mp if linear else preset.omega)
    spec = RolloutSpec(space=space, gamma=config.sac.gamma, max_path_len=config.path_buffer_len,
                       reuse_m=preset.reuse_m if use_planner else 0,
                       use_planner=use_planner,
                       direct_scale_by_omega=use_planner and not algo.discrete,
                       timeout_terminal=config.timeout_terminal, direct=config.direct,
                       split_large=algo.actions == "large", store_h1=config.sac_large_h1,
                       discrete=algo.discrete, ik=ik_space(config, env))
    action_size = spec.action_size
    agent = AGENTS[algo.agent]
    settings = dataclasses.asdict(getattr(config, agent.settings)) if agent.settings else {}
    agent_config = agent.make_config(config.sac, discrete_actions=DISCRETE_SIZE if algo.discrete else 0, **settings)
    networks = agent.make_networks(agent_config, env.obs_size, action_size)
    buffer = replay_lib.ReplayBuffer(capacity=config.replay_capacity, obs_size=env.obs_size, action_size=action_size)
    # Data parallelism (`parallel`): a 1-D mesh of `devices` devices (a no-op for one); the env batch and
    # the replay rows are split across it, the agent is replicated, jit partitions the steps.
    parallel.check_single_host()
    mesh = parallel.make_mesh(parallel.resolve_devices(config.devices, config.num_envs, config.sac.batch_size,
                                                       config.replay_capacity))
    init_rollout_fn = functools.partial(init_rollout, env, spec, num_envs=config.num_envs)
    init_replay_fn = functools.partial(replay_lib.init, buffer)
    rs_sharding = parallel.rollout_shardings(mesh, jax.eval_shape(init_rollout_fn, jax.random.PRNGKey(0)))
    replay_sharding = parallel.replay_shardings(mesh, jax.eval_shape(init_replay_fn))
    replicated = parallel.replicated(mesh)
    env_split = parallel.split_leading(mesh)
    return DeviceSteps(
        env=env, spec=spec, networks=networks, agent_config=agent_config, buffer=buffer, mesh=mesh,
        replicated=replicated, replay_sharding=replay_sharding,
        init_agent=functools.partial(agent.init, config=agent_config, obs_size=env.obs_size, action_size=action_size),
        # MoPA scripts evaluate the stochastic policy, the baselines (and TD3) the deterministic one.
        eval_deterministic=not use_planner or agent.eval_deterministic,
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
        init_rollout=jax.jit(init_rollout_fn, out_shardings=rs_sharding),
        init_replay=jax.jit(init_replay_fn, out_shardings=replay_sharding),
        update=jax.jit(functools.partial(agent.update_many, config=agent_config, num_updates=config.update_chunk,
                                         batch_sharding=env_split), out_shardings=(replicated, None)),
    )


def ik_space(config: TrainConfig, env):
    """sac_ik / mopa_sac_ik's end-effector action space (rotation weight 2 / 1, TASKS.md section 6); else None."""
    algo = config.algorithm
    if algo.actions != "ik":
        return None
    action_range = config.ik.action_range or IK_ACTION_RANGES[(config.env, algo.planner)]
    return make_ik_space(env, action_range, rot_weight=1.0 if algo.planner else 2.0)


def finish_and_store(env, spec: RolloutSpec, rs, replay, env_state, stepped, key, store):
    """`rollout.finish_step`, then the option and reused transitions into `replay` (masked by `store`)."""
    rs, out = finish_step(env, spec, rs, env_state, stepped, key)
    replay = replay_lib.insert(replay, out.option, out.option_mask & store)
    if out.reused_mask.shape[0]:
        replay = replay_lib.insert(replay, out.reused, out.reused_mask & store)
    return rs, replay, out


class Trainer:
    """Builds env, agent, replay, planner pool and the jitted steps from a `TrainConfig`, and runs them."""

    def __init__(self, config: TrainConfig, planner_pool: bool = True):
        """Build the env, agent and compiled steps of `config` (`device_steps`: shared with earlier Trainers of
        the same shapes in this process); `planner_pool=False` starts no planner workers (for inspecting
        shapes or restoring a checkpoint; `run` then cannot plan)."""
        self.config = config
        preset = config.preset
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
        self.pool = None
        self.timing: Counter = Counter()  # host seconds per loop phase since the last eval (see _lap)
        self._phase_s: Counter = Counter()  # the same since the run started (the status line's windows)
        self._window_decisions = 0
        self._serial = 0
        self._stash: dict = {}  # finished plans collected for the other rollout (train vs eval)
        if config.algorithm.planner and planner_pool:
            from mopa_jax.planner import PlannerPool

            planner = config.planner
            workers = planner.workers or os.cpu_count() or 1
            self.pool = PlannerPool(self.env.planner_spec(), num_workers=workers, algorithm=planner.algorithm,
                                    time_limit=preset.planner_time_limit, seed=config.seed,
                                    invalid_target=planner.invalid_target, simplify=planner.simplify)

    # ---- device steps -----------------------------------------------------------------------------
    def _decide(self, rs, policy_params, key, random_actions: bool = False, deterministic: bool = False):
        """`rollout.decide` on the device: (rollout state, planner requests)."""
        u = self._sample_actions(rs.env.obs, policy_params, key, random_actions=random_actions,
                                 deterministic=deterministic)
        return self._route(rs, u)

    def _advance(self, rs, replay, key, store=True):
        """`rollout.advance` on the device, storing its transitions in `replay` unless `store` is False."""
        target, stepping, q_ref = self._step_targets(rs)
        env_state, stepped = self._step_envs(rs.env, target, stepping, q_ref)
        return self._finish_and_store(rs, replay, env_state, stepped, key, store)

    # ---- planner round trip -----------------------------------------------------------------------
    def _submit(self, requests, waiting: set, id_offset: int) -> None:
        """Send the masked requests to the pool.

        A request id is `(env index + id_offset, serial)`: unique per request (so every request gets its own
        planner seed), with the env recoverable from it; train envs use offset 0, eval envs EVAL_ID_OFFSET.
        """
        rows = np.flatnonzero(np.asarray(requests.mask))
        if len(rows) == 0:
            return
        qpos, goal, attach = np.asarray(requests.qpos), np.asarray(requests.goal), np.asarray(requests.attach)
        batch = []
        for i in rows:
            self._serial += 1
            rid = (int(i) + id_offset, self._serial)
            batch.append((rid, qpos[i], goal[i], bool(attach[i])))
            waiting.add(rid)
        self.pool.submit(batch)

    def _collect(self, waiting: set, block: bool) -> list:
        """Finished plans whose request id is in `waiting` (others are kept for their rollout)."""
        mine = [(i, self._stash.pop(i)) for i in list(self._stash) if i in waiting]
        if not mine:
            got = self.pool.collect(timeout=0.0)
            if not got and block:
                got = self.pool.collect(timeout=5.0 * self.config.preset.planner_time_limit + 5.0, min_results=1)
            for i, result in got:
                if i in waiting:
                    mine.append((i, result))
                else:
                    self._stash[i] = result
        return mine

    def _deliver(self, rs, waiting: set, counters: Counters | None, block: bool, id_offset: int = 0):
        """Collect finished plans for this rollout and install them on the device."""
        if self.pool is None or not waiting:
            return rs
        results = [(rid[0] - id_offset, rid, r) for rid, r in self._collect(waiting, block)]
        if not results:
            return rs
        packed = pack_plans([(env_id, r) for env_id, _, r in results[: rs.mode.shape[0]]], rs.mode.shape[0],
                            self.spec.max_path_len, self.env.horizon, self.env.dof)
        ids, paths, lens, statuses, too_long = packed
        for _, rid, _ in results[: rs.mode.shape[0]]:
            waiting.discard(rid)
        if counters is not None:
            counters.plan_status.update(statuses)
            counters.plans_too_long += too_long
            counters.path_len_sum += int(np.sum(np.maximum(lens, 1)[ids < len(ids)]))
        return self._receive(rs, jnp.asarray(ids), jnp.asarray(paths), jnp.asarray(lens))

    # ---- evaluation -------------------------------------------------------------------------------
    def evaluate(self, agent_state, replay, key, on_step=None):
        """`eval_episodes` episodes on fresh envs (the first episode of each env, in rounds of `num_envs`).

        MoPA scripts evaluate the stochastic policy, the SAC baselines (and TD3) the deterministic one (TASKS.md 6).
        `on_step(rs_before, out, rs_after)`, if given, sees every `advance` (e.g. `video.EpisodeRecorder`).
        Returns (metrics dict, replay) — the replay passes through the donated step unchanged.
        """
        n = self.config.num_envs
        stats = {k: [] for k in ("success", "ret", "length", "contact_force", "planner_fraction")}
        rounds = math.ceil(self.config.eval_episodes / n)
        for _ in range(rounds):
            key, init_key = jax.random.split(key)
            rs = self._init_rollout(init_key)
            done = np.zeros(n, bool)
            first = {k: np.zeros(n) for k in stats}
            waiting: set = set()
            while not done.all():
                key, k1, k2 = jax.random.split(key, 3)
                rs, requests = self._decide(rs, agent_state.policy_params, k1, deterministic=self._eval_deterministic)
                if self.pool is not None:
                    self._submit(jax.device_get(requests), waiting, EVAL_ID_OFFSET)
                    rs = self._deliver(rs, waiting, None, block=len(waiting) == n, id_offset=EVAL_ID_OFFSET)
                rs_before = rs
                rs, replay, out = self._advance(rs, replay, k2, False)
                if on_step is not None:
                    on_step(rs_before, out, rs)
                ep = jax.device_get(out.episodes)
                new = np.asarray(ep.mask) & ~done
                for k in first:
                    first[k][new] = np.asarray(getattr(ep, k))[new]
                done |= new
            while self.pool is not None and waiting:  # drain this round's outstanding plans
                waiting.difference_update(i for i, _ in self._collect(waiting, block=True))
            for k in stats:
                stats[k].extend(first[k].tolist())
        take = self.config.eval_episodes
        mean = {k: float(np.mean(v[:take])) for k, v in stats.items()}
        return {"success_rate": mean["success"], "return": mean["ret"], "contact_force": mean["contact_force"],
                "episode_length": mean["length"], "mp_fraction": mean["planner_fraction"]}, replay

    # ---- the run ----------------------------------------------------------------------------------
    def run(self) -> Path:
        cfg = self.config
        if cfg.algorithm.planner and self.pool is None:
            raise RuntimeError(f"{cfg.algo} needs the planner pool: build the Trainer with planner_pool=True")
        log_dir = Path(cfg.log_dir)
        ckpt_dir = log_dir / "checkpoint"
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
        metrics_path = log_dir / "metrics.csv"
        self._window_decisions = counters.transitions - counters.reused_transitions
        writer = _TensorBoard(log_dir)
        total = cfg.steps
        start_wall = time.time() - counters.wall_s  # wall-clock continues across --resume
        self._start_wall = start_wall
        last_metrics = None
        interrupted = {"flag": False}

        def on_sigint(signum, frame):
            interrupted["flag"] = True

        old_handler = signal.signal(signal.SIGINT, on_sigint)
        bar = _progress(total, counters.env_steps, cfg.progress)
        train_success = []
        waiting: set = set()
        t_rate, s_rate = time.time(), counters.env_steps
        deadline = time.time() + 60 * cfg.max_minutes if cfg.max_minutes else math.inf
        out_of_time = False
        episodes = {"done": 0, "succeeded": 0}  # training episodes finished since this run() started

        def snapshot() -> status_lib.Snapshot:
            return status_lib.Snapshot(
                clock=time.perf_counter(), env_steps=counters.env_steps, updates=counters.updates,
                decisions=counters.transitions - counters.reused_transitions,
                planner_decisions=counters.planner_transitions, plans=sum(counters.plan_status.values()),
                episodes=episodes["done"], successes=episodes["succeeded"], phase_s=dict(self._phase_s))

        status_prev, status_last = snapshot(), None
        try:
            while counters.env_steps < total and not interrupted["flag"]:
                if time.time() >= deadline:
                    out_of_time = True
                    break
                key, k_act, k_adv = jax.random.split(key, 3)
                warmup = counters.transitions < cfg.start_steps
                tick = time.perf_counter()
                rs, requests = self._decide(rs, agent_state.policy_params, k_act, random_actions=warmup)
                if self.pool is not None:
                    self._submit(jax.device_get(requests), waiting, 0)
                    tick = self._lap("decide", tick)
                    rs = self._deliver(rs, waiting, counters, block=len(waiting) == cfg.num_envs)
                    tick = self._lap("planner_wait", tick)
                rs, replay, out = self._advance(rs, replay, k_adv)
                small = jax.device_get((out.env_steps, out.stored, out.stored_planner, out.stored_reused,
                                        out.contact_overflow, out.episodes.mask, out.episodes.success))
                tick = self._lap("env_step", tick)
                steps, stored, stored_planner, stored_reused, overflow, ep_mask, ep_succ = small
                counters.contact_overflow_steps += int(overflow)
                counters.env_steps += int(steps)
                counters.transitions += int(stored)
                counters.planner_transitions += int(stored_planner)
                counters.reused_transitions += int(stored_reused)
                finished = np.asarray(ep_succ)[np.asarray(ep_mask)].tolist()
                train_success.extend(finished)
                episodes["done"] += len(finished)
                episodes["succeeded"] += int(sum(finished))
                bar.update(_bar_steps(bar, int(steps), total))
                # One update per stored transition after the warm-up, in fixed-size scan chunks.
                if counters.transitions >= cfg.start_steps and cfg.updates_per_transition > 0:
                    counters.update_debt += cfg.updates_per_transition * int(stored)
                    while counters.update_debt >= cfg.update_chunk:
                        key, k = jax.random.split(key)
                        agent_state, last_metrics = self._update(agent_state, replay, k)
                        counters.update_debt -= cfg.update_chunk
                        counters.updates += cfg.update_chunk
                    if cfg.profile and last_metrics is not None:
                        jax.block_until_ready(last_metrics)
                    tick = self._lap("update", tick)
                    if last_metrics is not None and not bool(last_metrics.finite):
                        self._save(ckpt_dir, agent_state, replay, key, counters)
                        raise TrainingError(
                            f"non-finite SAC loss at env step {counters.env_steps} (update {counters.updates}); "
                            f"checkpoint saved in {ckpt_dir}")
                if (counters.env_steps >= counters.next_eval or counters.env_steps >= total
                        or time.time() >= deadline):
                    key, k = jax.random.split(key)
                    row, replay = self._eval_row(k, agent_state, replay, counters, last_metrics, start_wall,
                                                 t_rate, s_rate, train_success)
                    t_rate, s_rate, train_success = time.time(), counters.env_steps, []
                    tick = time.perf_counter()
                    _append_csv(metrics_path, row)
                    writer.write(row)
                    bar.set_postfix(success=f"{row['success_rate']:.2f}", sps=f"{row['steps_per_s']:.0f}")
                    counters.next_eval += cfg.eval_interval
                if counters.env_steps >= counters.next_ckpt:
                    self._save(ckpt_dir, agent_state, replay, key, counters)
                    counters.next_ckpt += cfg.ckpt_interval
                if status_lib.due(time.perf_counter(), status_last, cfg.status_interval_s):
                    now = snapshot()
                    _print_status(bar, cfg.progress, status_lib.status_line(
                        status_prev, now, elapsed_s=time.time() - start_wall, total_steps=total,
                        planner=cfg.algorithm.planner))
                    status_prev, status_last = now, now.clock
        finally:
            signal.signal(signal.SIGINT, old_handler)
            bar.close()
            writer.close()
        self._save(ckpt_dir, agent_state, replay, key, counters)
        if out_of_time:
            print(f"--max-minutes {cfg.max_minutes} reached at env step {counters.env_steps}; checkpoint saved in "
                  f"{ckpt_dir}; continue with --resume", file=sys.stderr)
        if interrupted["flag"]:
            print(f"interrupted at env step {counters.env_steps}; checkpoint saved in {ckpt_dir}; "
                  f"continue with --resume", file=sys.stderr)
        self.counters = counters
        return log_dir

    def _lap(self, phase: str, tick: float) -> float:
        """Add the host time since `tick` to `phase`; returns now. Device work that was only dispatched
        is counted where the host next waits for it, unless `profile` blocks after each phase."""
        now = time.perf_counter()
        self.timing[phase] += now - tick
        self._phase_s[phase] += now - tick
        return now

    def _eval_row(self, key, agent_state, replay, counters, last_metrics, start_wall, t_rate, s_rate, train_success):
        now = time.time()
        sps = status_lib.rate(counters.env_steps - s_rate, now - t_rate)
        recorder = self._video_recorder(counters)
        ev, replay = self.evaluate(agent_state, replay, key, on_step=recorder)
        if recorder is not None:
            self._write_video(recorder, counters.env_steps)
        status = counters.plan_status
        plans = sum(status.values())
        row = {"env_steps": counters.env_steps, "wall_s": round(now - start_wall, 2),
               "transitions": counters.transitions, "planner_transitions": counters.planner_transitions,
               "reused_transitions": counters.reused_transitions, "updates": counters.updates, **ev, "steps_per_s": round(sps, 1),
               "train_success_rate": float(np.mean(train_success)) if train_success else float("nan"),
               "plans": plans, "mean_path_len": counters.path_len_sum / plans if plans else 0.0}
        for s in ("interpolated", "planned", "goal_adjusted", "failed"):
            row[f"plan_{s}"] = status.get(s, 0)
        row["plan_too_long"] = counters.plans_too_long
        row["contact_overflow_steps"] = counters.contact_overflow_steps
        # Time split of the window since the last row (the previous eval is not part of it).
        for phase, share in status_lib.phase_shares(self.timing, sum(self.timing.values())).items():
            row[f"time_{phase}"] = round(share, 4)
        row["decisions_per_s"] = round(status_lib.rate(
            counters.transitions - counters.reused_transitions - self._window_decisions, now - t_rate), 1)
        self._window_decisions = counters.transitions - counters.reused_transitions
        self.timing.clear()
        for name in ("critic_loss", "actor_loss", "alpha", "entropy"):
            # TD3 has no alpha / entropy: those stay nan.
            row[name] = float(getattr(last_metrics, name, float("nan"))) if last_metrics is not None else float("nan")
        return row, replay

    _video_off = False  # set when no headless GL backend exists: later eval videos are skipped

    def _video_recorder(self, counters):
        """An `EpisodeRecorder` if this eval is a `video_every`-th one (and rendering works), else None."""
        every = self.config.video_every
        if not every or self._video_off or (counters.next_eval // self.config.eval_interval) % every:
            return None
        from mopa_jax.video import EpisodeRecorder

        return EpisodeRecorder()

    def _write_video(self, recorder, env_steps: int) -> None:
        """Write the recorded eval episode to `<log_dir>/videos/eval_<env_steps>.mp4`."""
        from mopa_jax.envs.render import RenderUnavailable
        from mopa_jax.video import write_video

        try:
            write_video(self.env, recorder, Path(self.config.log_dir) / "videos" / f"eval_{env_steps:09d}.mp4")
        except RenderUnavailable as err:
            self._video_off = True
            print(f"--video-every: eval videos skipped, {err}", file=sys.stderr)

    def _save(self, ckpt_dir, agent_state, replay, key, counters):
        counters.wall_s = time.time() - self._start_wall
        ckpt_lib.save(ckpt_dir, {AGENT_KEY: agent_state, "replay": replay, "key": key},
                      meta={"counters": counters.to_dict(), "config": json.loads(self.config.to_json())})

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()
            self.pool = None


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
    for row, (env_id, result) in enumerate(results[:num_envs]):
        path = np.asarray(result.path, np.float32)
        status = str(getattr(result.status, "name", result.status)).lower()
        if len(path) > length + 1:
            too_long += 1
            if length < horizon:  # it would be cut inside the episode: fail it instead
                path, status = path[:1], "failed"
            else:
                path = path[: length + 1]
        failed = len(path) < 2
        if failed:  # hold the start for one env step
            path = np.concatenate([path[:1], path[:1]], axis=0)
        ids[row], lens[row] = env_id, 0 if failed else len(path) - 1
        paths[row, : len(path)] = path
        statuses[status] += 1
    return ids, paths, lens, statuses, too_long


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


class _TensorBoard:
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

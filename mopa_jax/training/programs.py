"""The device programs of a training config: the env, agent and replay layout and every jitted step (`DeviceSteps`),
plus the run statistics the training steps count on the device (`RunStats`).

`device_steps(config)` builds them once per process for each set of device-relevant settings (`device_key`).
The collector (`collect`), the evaluator (`evaluator`) and the trainer (`train`) call them; this module imports
none of those. The steps are the collector's pure functions compiled apart (decide = `sample_actions` ->
`route_decisions`, advance = `step_targets` -> `step_envs` -> `finish_step`, all in `rollout`) so that the physics
(`rollout.compile_step_envs`) and the reset compile once per task and batch, whatever the algorithm.

Training counts on the device (env steps, stored transitions by kind, the H of the planner options, episodes, their
successes and returns, contact overflows, updates):
`finish_and_store` inserts an advance's transitions and adds them to `RunStats`, which also keeps the update
debt (one gradient update per stored transition after the warm-up, as clvrai/mopa-rl, `rl/trainer.py`), and
`pay_debt` runs every update chunk the debt allows in one compiled call (a `lax.while_loop` of `lax.scan` chunks),
keeping "every loss finite so far" on the device. The host reads `RunStats` only when it writes a metrics or status
row or a checkpoint. Without a planner nothing in an iteration needs the host, so `run_iterations` runs K whole
iterations (decide -> advance -> store -> updates) of a `TrainState` in one compiled `lax.scan`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from mopa_jax import envs
from mopa_jax import parallel
from mopa_jax import replay as replay_lib
from mopa_jax.agents import AGENTS
from mopa_jax.training.metrics import Counters
from mopa_jax.rollout import (IDLE, EpisodeStats, RolloutSpec, StepOutput, compile_reset, compile_step_envs,
                              finish_step, idle_from, receive_plans, rollout_of, route_decisions, sample_actions,
                              sample_policy_groups, step_envs, step_targets)
from mopa_jax.training.train_config import TrainConfig

# TrainConfig fields (dotted paths, `train_config.FLAG_PATHS`) that only the host loop and the planner pool read:
# two configs that differ in these alone build the same device programs (`device_steps`). `start_steps` and
# `updates_per_transition` reach the device as data (`RunStats.start_steps`, `.updates_per_transition`),
# `iterations_per_call` as the static argument of `LearnSteps.run_iterations`.
HOST_ONLY_FIELDS = ("total_steps", "seed", "log_dir", "preset.planner.workers", "preset.planner.algorithm",
                    "preset.planner.invalid_target", "preset.planner.simplify", "preset.planner.iterations",
                    "eval_interval", "eval_episodes", "eval_batch", "eval_envs", "ckpt_interval", "keep_checkpoints",
                    "start_steps", "updates_per_transition", "max_minutes", "resume", "progress", "profile",
                    "reproducible", "video_every", "status_interval_s", "iterations_per_call")


@struct.dataclass
class RunStats:
    """The training run's statistics on the device (all scalars), updated by `finish_and_store` and `pay_debt`.

    The counts mirror `metrics.Counters` (`to_counters` / `of_counters`); `warmup` is "fewer than `start_steps`
    transitions stored" (the next decision acts uniformly at random); `finite`: every update's losses were
    finite; `losses`: the agent's metrics of the last update chunk (nan before the first).
    """

    env_steps: jax.Array
    transitions: jax.Array
    planner_transitions: jax.Array
    reused_transitions: jax.Array
    contact_overflow_steps: jax.Array
    episodes: jax.Array
    successes: jax.Array
    updates: jax.Array
    update_debt: jax.Array
    start_steps: jax.Array
    updates_per_transition: jax.Array
    warmup: jax.Array
    finite: jax.Array
    losses: Any
    planner_steps: jax.Array  # sum of H over the stored planner options (failed plans: H = 1)
    planner_steps_max: jax.Array  # the largest H of a stored planner option
    episode_return_sum: jax.Array  # f32: summed (undiscounted) returns of the finished training episodes

    COUNTS = ("env_steps", "transitions", "planner_transitions", "reused_transitions", "contact_overflow_steps",
              "episodes", "successes", "updates", "planner_steps", "planner_steps_max")

    @classmethod
    def of_counters(cls, counters: Counters, losses: Any, start_steps: int, updates_per_transition: float
                    ) -> "RunStats":
        """The statistics of a run whose host counters are `counters` (a fresh or a resumed run); `losses` a
        template of the agent's update metrics (filled with nan)."""
        counts = {name: jnp.int32(getattr(counters, name)) for name in cls.COUNTS}
        nan = jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype) if jnp.issubdtype(s.dtype, jnp.floating)
                           else jnp.ones(s.shape, s.dtype), losses)
        return cls(**counts, update_debt=jnp.float32(counters.update_debt), start_steps=jnp.int32(start_steps),
                   episode_return_sum=jnp.float32(counters.episode_return_sum),
                   updates_per_transition=jnp.float32(updates_per_transition),
                   warmup=jnp.bool_(counters.transitions < start_steps), finite=jnp.bool_(True), losses=nan)

    def to_counters(self, counters: Counters) -> None:
        """Write host-side (`jax.device_get`) statistics into `counters`."""
        for name in self.COUNTS:
            setattr(counters, name, int(getattr(self, name)))
        counters.update_debt = float(self.update_debt)
        counters.episode_return_sum = float(self.episode_return_sum)


def count_step(stats: RunStats, out: StepOutput) -> RunStats:
    """`stats` after one `advance` (`out`): its env steps, stored transitions (and the H of the planner options),
    episodes (and their returns) and contact overflows, and `updates_per_transition` updates of debt per stored
    transition once `start_steps` are stored."""
    transitions = stats.transitions + out.stored
    warm = transitions >= stats.start_steps
    planner_h = jnp.where(out.option_planner, out.option.steps, 0.0).astype(jnp.int32)
    return stats.replace(
        env_steps=stats.env_steps + out.env_steps, transitions=transitions,
        planner_transitions=stats.planner_transitions + out.stored_planner,
        reused_transitions=stats.reused_transitions + out.stored_reused,
        contact_overflow_steps=stats.contact_overflow_steps + out.contact_overflow,
        episodes=stats.episodes + jnp.sum(out.episodes.mask), successes=stats.successes + jnp.sum(out.episodes.success),
        planner_steps=stats.planner_steps + jnp.sum(planner_h),
        planner_steps_max=jnp.maximum(stats.planner_steps_max, jnp.max(planner_h, initial=0)),
        episode_return_sum=stats.episode_return_sum + jnp.sum(jnp.where(out.episodes.mask, out.episodes.ret, 0.0)),
        update_debt=stats.update_debt + jnp.where(warm, stats.updates_per_transition * out.stored, 0.0),
        warmup=~warm)


def finish_and_store(env, spec: RolloutSpec, rs, replay, stats: RunStats, env_state, stepped, key):
    """`rollout.finish_step`, then the option and reused transitions into `replay`, counted in `stats`; returns
    (rollout state, replay, stats, step output)."""
    rs, out = finish_step(env, spec, rs, env_state, stepped, key)
    replay = replay_lib.insert(replay, out.option, out.option_mask)
    if out.reused_mask.shape[0]:
        replay = replay_lib.insert(replay, out.reused, out.reused_mask)
    return rs, replay, count_step(stats, out), out


def finish_episodes(env, spec: RolloutSpec, rs, env_state, stepped, key
                    ) -> tuple[Any, EpisodeStats, jax.Array, jax.Array]:
    """Evaluation's finish: `rollout.finish_step` without reuse or replay, and an env whose episode ended goes
    `IDLE` (an evaluation keeps each env's first episode: it neither decides nor steps again). Returns (rollout
    state, the episodes that ended, the stepping envs whose step may have dropped a contact:
    `StepOutput.contact_overflow`, and the env steps taken: `StepOutput.env_steps`)."""
    rs, out = finish_step(env, dataclasses.replace(spec, reuse_m=0), rs, env_state, stepped, key)
    rs = rs.replace(mode=jnp.where(out.episodes.mask, IDLE, rs.mode))
    return rs, out.episodes, out.contact_overflow, out.env_steps


def pay_debt(update_many: Callable[..., tuple[Any, Any]], chunk: int, agent, replay, stats: RunStats, key: jax.Array
             ) -> tuple[Any, RunStats]:
    """Every chunk of `chunk` updates (`update_many`: agent, replay, key -> agent, metrics) that the update debt of
    `stats` pays for, in one `lax.while_loop`; returns (agent, stats) with the debt, the update count, `finite`
    and the last chunk's `losses` updated."""
    def unpaid(carry):
        return carry[2].update_debt >= chunk

    def one_chunk(carry):
        agent, i, stats = carry
        agent, metrics = update_many(agent, replay, jax.random.fold_in(key, i))
        return agent, i + 1, stats.replace(update_debt=stats.update_debt - chunk, updates=stats.updates + chunk,
                                           finite=stats.finite & metrics.finite, losses=metrics)

    agent, _, stats = jax.lax.while_loop(unpaid, one_chunk, (agent, jnp.int32(0), stats))
    return agent, stats


@struct.dataclass
class TrainState:
    """The device state of a training run between loop iterations."""

    agent: Any  # the agent state (SACState / TD3State)
    replay: Any
    rs: Any  # the training RolloutState
    stats: RunStats
    key: jax.Array


def run_iterations(env, spec: RolloutSpec, networks, update_many: Callable[..., tuple[Any, Any]], chunk: int,
                   state: TrainState, num_iterations: int) -> TrainState:
    """`num_iterations` training iterations of a mode without the planner in one `lax.scan`: decide (the warm-up
    flag of `state.stats`) -> advance -> store and count -> `pay_debt`, as the trainer's loop does them one by one."""
    if spec.mode.uses_planner:
        raise ValueError(f"{type(spec.mode).__name__} plans on the host: its iterations cannot run on the device alone")

    def one_iteration(state: TrainState, _) -> tuple[TrainState, None]:
        key, k_decide, k_advance, k_update = jax.random.split(state.key, 4)
        u = sample_actions(spec, networks, state.rs.env.obs, state.agent.policy_params, k_decide, state.stats.warmup)
        rs, _ = route_decisions(env, spec, state.rs, u)
        target, stepping, q_ref = step_targets(env, spec, rs)
        env_state, stepped = step_envs(env, rs.env, target, stepping, q_ref)
        rs, replay, stats, _ = finish_and_store(env, spec, rs, state.replay, state.stats, env_state, stepped,
                                                k_advance)
        agent, stats = pay_debt(update_many, chunk, state.agent, replay, stats, k_update)
        return TrainState(agent=agent, replay=replay, rs=rs, stats=stats, key=key), None

    return jax.lax.scan(one_iteration, state, None, length=num_iterations)[0]


@dataclass(frozen=True)
class DecideSteps:
    """Decide, compiled (`collect.decide`, the evaluator): the policy's actions or the warm-up action, picked by a
    device flag (`sample_actions`; evaluation's K policies, one per group of rows: `sample_policy_groups`), their
    routing into planner requests or direct paths (`route`), the planner's paths installed (`receive`, the planner
    link's upload) and evaluation's unused rows left idle from an index (`idle_from`)."""

    sample_actions: Callable[..., jax.Array]
    sample_policy_groups: Callable[..., jax.Array]
    route: Callable[..., Any]
    receive: Callable[..., Any]
    idle_from: Callable[..., Any]


@dataclass(frozen=True)
class AdvanceSteps:
    """Advance, compiled (`collect.advance_and_store` / `advance_episodes`): the step's waypoint targets
    (`step_targets`), the physics (`step_envs`, `rollout.compile_step_envs`) and the bookkeeping, training's with the
    replay insert and `RunStats` (`finish_and_store`) or evaluation's without (`finish_episodes`)."""

    step_targets: Callable[..., Any]
    step_envs: Callable[..., Any]
    finish_and_store: Callable[..., Any]
    finish_episodes: Callable[..., Any]


@dataclass(frozen=True)
class LearnSteps:
    """The agent's updates, compiled (the trainer): one chunk of `update_chunk` updates (`update`), every chunk the
    update debt pays for (`pay_debt`), and `run_iterations(state, num_iterations)` (K static and positional): K
    whole iterations of a mode without the planner in one call."""

    update: Callable[..., Any]
    pay_debt: Callable[..., Any]
    run_iterations: Callable[..., Any]


@dataclass(frozen=True)
class DeviceSteps:
    """The env, agent and replay layout of a config, its initial states, and its jitted device steps grouped by the
    part of the iteration that calls them: `decide`, `advance`, `learn` (`device_steps`)."""

    env: envs.Env
    spec: RolloutSpec
    networks: Any  # the agent's (`agents.Agent.make_networks`)
    agent_config: Any  # the agent's config (`agents.Agent.make_config`): SACConfig or TD3Config
    buffer: replay_lib.ReplayBuffer
    shardings: parallel.Shardings  # the mesh and where the rollout, the replay and the agent live on it
    eval_deterministic: bool
    update_chunk: int
    init_agent: Callable[[jax.Array], Any]
    init_rollout: Callable[[jax.Array], Any]
    init_replay: Callable[[], Any]
    decide: DecideSteps
    advance: AdvanceSteps
    learn: LearnSteps

    def init_stats(self, counters: Counters, start_steps: int, updates_per_transition: float) -> RunStats:
        """The device `RunStats` of a run at `counters` (replicated over the mesh)."""
        agent = jax.eval_shape(self.init_agent, jax.random.PRNGKey(0))
        losses = jax.eval_shape(self.learn.update, agent, jax.eval_shape(self.init_replay), jax.random.PRNGKey(0))[1]
        return jax.device_put(RunStats.of_counters(counters, losses, start_steps, updates_per_transition),
                              self.shardings.replicated)


_DEVICE_STEPS: "OrderedDict[tuple, DeviceSteps]" = OrderedDict()
_DEVICE_STEPS_KEPT = 64


def device_steps(config: TrainConfig, num_devices: int | None = None) -> DeviceSteps:
    """The `DeviceSteps` of `config`, shared by every caller in this process whose config differs only in
    `HOST_ONLY_FIELDS`: each jitted step is traced (and compiled, or read from the persistent cache) once
    per process, not once per Trainer (tracing an MJX step alone takes 10-40 s on a 2-core CPU). The last
    `_DEVICE_STEPS_KEPT` configurations are kept.

    `num_devices`: the device count `parallel.resolve_devices` gave for `config` (the CLI resolves it once, before
    it claims the log dir, and hands it down); None resolves it here, on a first build."""
    if num_devices is not None and config.devices and num_devices != config.devices:
        raise ValueError(f"num_devices = {num_devices}, but the config asks for devices = {config.devices}")
    key = device_key(config)
    if key not in _DEVICE_STEPS:
        if num_devices is None:
            num_devices = parallel.resolve_devices(config.devices, config.num_envs, config.sac.batch_size,
                                                   config.replay_capacity)
        _DEVICE_STEPS[key] = _build_device_steps(config, num_devices)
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


def _env_preset(preset: Any) -> Any:
    """`preset` with its host-only planner settings (`HOST_ONLY_FIELDS`: workers, algorithm, ...) at their defaults:
    the Env of a `DeviceSteps` must not depend on them, or two configs with the same device key would build two
    Env objects (and trace the env's programs twice); the pool reads them from the config (`start_pool`)."""
    names = [path.rpartition(".")[2] for path in HOST_ONLY_FIELDS if path.startswith("preset.planner.")]
    default = type(preset.planner)()
    return preset.replace(planner=dataclasses.replace(preset.planner, **{n: getattr(default, n) for n in names}))


def _build_device_steps(config: TrainConfig, num_devices: int) -> DeviceSteps:
    preset = config.preset
    algo = config.algorithm
    task_options = ({} if config.obstacles else {"obstacles": False}) | {"physics": config.physics}
    env_preset = _env_preset(preset)
    env = envs.make(config.env, **{k: getattr(env_preset, k) for k in env_preset.__dataclass_fields__},
                    **task_options)
    mode = algo.mode.build(env, config.mode_options)
    spec = RolloutSpec(mode=mode, gamma=config.sac.gamma, max_path_len=config.path_buffer_len,
                       reuse_m=preset.reuse_m, timeout_terminal=config.timeout_terminal)
    action_size = spec.action_size
    agent = AGENTS[algo.agent]
    settings = dataclasses.asdict(getattr(config, agent.settings)) if agent.settings else {}
    agent_config = agent.make_config(config.sac, discrete_actions=mode.discrete_actions, **settings)
    networks = agent.make_networks(agent_config, env.obs_size, action_size)
    buffer = replay_lib.ReplayBuffer(capacity=config.replay_capacity, obs_size=env.obs_size, action_size=action_size)
    # Data parallelism (`parallel`): a 1-D mesh of `devices` devices (a no-op for one); the env batch and
    # the replay rows are split across it, the agent is replicated, jit partitions the steps.
    parallel.check_single_host()
    mesh = parallel.make_mesh(num_devices)
    init_replay_fn = functools.partial(replay_lib.init, buffer)
    # The rollout layout from the reset's placeholder states (the reset's output has their layout: the physics
    # step maps a batch state to one of the same types), so no MJX program is traced for it.
    reset = compile_reset(env, mesh)
    key = jax.random.PRNGKey(0)
    keys = jax.eval_shape(functools.partial(jax.random.split, num=config.num_envs), key)
    env_shape = jax.eval_shape(reset.func.placeholders, keys, reset.keywords["time_limit"])[0]
    shardings = parallel.run_shardings(mesh, jax.eval_shape(functools.partial(rollout_of, env, spec), env_shape, key),
                                       jax.eval_shape(init_replay_fn))
    rs_sharding, replay_sharding = shardings.rollout, shardings.replay
    replicated, env_split = shardings.replicated, shardings.env_split
    state_sharding = TrainState(agent=replicated, replay=replay_sharding, rs=rs_sharding, stats=replicated,
                                key=replicated)
    update_many = functools.partial(agent.update_many, config=agent_config, num_updates=config.update_chunk,
                                    batch_sharding=env_split)
    return DeviceSteps(
        env=env, spec=spec, networks=networks, agent_config=agent_config, buffer=buffer, shardings=shardings,
        eval_deterministic=algo.eval_deterministic, update_chunk=config.update_chunk,
        init_agent=functools.partial(agent.init, config=agent_config, obs_size=env.obs_size, action_size=action_size),
        # `init_rollout` as the task's reset (`compile_reset`: through the physics step, shared by every algorithm)
        # and this configuration's rollout zeros around it.
        init_rollout=functools.partial(
            _init_rollout, reset, jax.jit(functools.partial(rollout_of, env, spec), out_shardings=rs_sharding),
            config.num_envs),
        init_replay=jax.jit(init_replay_fn, out_shardings=replay_sharding),
        # `decide` as two compiled steps: the policy sample (per sampling mode) and the routing (once).
        decide=DecideSteps(
            sample_actions=jax.jit(functools.partial(sample_actions, spec, networks),
                                   static_argnames=("deterministic",), out_shardings=env_split),
            sample_policy_groups=jax.jit(functools.partial(sample_policy_groups, spec, networks),
                                         static_argnames=("group_size", "deterministic"), out_shardings=env_split),
            route=jax.jit(functools.partial(route_decisions, env, spec), out_shardings=(rs_sharding, env_split)),
            receive=jax.jit(receive_plans, out_shardings=rs_sharding),
            idle_from=jax.jit(idle_from, out_shardings=rs_sharding)),
        # `advance` as three compiled steps: the waypoint targets, the physics (`compile_step_envs`: the same
        # program for every algorithm, the tests and the benchmarks of a task) and the bookkeeping: training's
        # with the replay insert and the run statistics (the replay donated, so the insert updates it in place),
        # evaluation's without either.
        advance=AdvanceSteps(
            step_targets=jax.jit(functools.partial(step_targets, env, spec), out_shardings=(env_split,) * 3),
            step_envs=compile_step_envs(env, mesh),
            finish_and_store=jax.jit(functools.partial(finish_and_store, env, spec), donate_argnums=(1,),
                                     out_shardings=(rs_sharding, replay_sharding, replicated, None)),
            finish_episodes=jax.jit(functools.partial(finish_episodes, env, spec),
                                    out_shardings=(rs_sharding, None, None, None))),
        learn=LearnSteps(
            update=jax.jit(update_many, out_shardings=(replicated, None)),
            pay_debt=jax.jit(functools.partial(pay_debt, update_many, config.update_chunk),
                             out_shardings=(replicated, replicated)),
            # Explicit shardings: a state from `Trainer.start` and one from this call share one program.
            run_iterations=jax.jit(functools.partial(run_iterations, env, spec, networks, update_many,
                                                     config.update_chunk),
                                   static_argnums=(1,), in_shardings=(state_sharding,),
                                   out_shardings=state_sharding)),
    )


def _init_rollout(reset: Callable[[jax.Array], Any], rollout_of_batch: Callable[..., Any], num_envs: int,
                  key: jax.Array, envs: int | None = None):
    """`rollout.init_rollout` (the same keys and values) from a compiled batch reset and `rollout_of`: `num_envs`
    envs, or `envs` (another batch shape: its programs compile apart)."""
    key, reset_key = jax.random.split(key)
    return rollout_of_batch(reset(jax.random.split(reset_key, envs or num_envs)), key)

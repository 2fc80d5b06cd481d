"""The batched MoPA collector on the device (paper Alg. 1, Sec. 3.2 and 3.4).

Every env is in one of three modes: `ACT` (waiting for a policy decision), `WAIT` (a planner request
is out on the host pool) or `FOLLOW` (executing a path, one waypoint per env step); an evaluation env whose
first episode has ended, or that evaluates no policy, is `IDLE`: it neither decides nor steps. A direct action
is a path of one waypoint computed on the device; a planner action gets its path from the host; a
failed plan is a one-waypoint path that holds the current joints. So one mechanism covers all three
kinds of decision: when a path ends (or the episode does) the option's semi-MDP transition is
emitted with `H` = executed waypoints and reward `sum_k gamma^k r_k`, plus up to M reused
sub-segments for planner paths.

One iteration is decide (`sample_actions` -> `route_decisions`) -> (planner requests out) -> `receive_plans`
-> advance (`step_targets` -> `step_envs` -> `finish_step`); each is a pure function of `RolloutState`, and the
trainer jits them apart (`mopa_jax.training.programs`), so that the routing compiles once for both sampling modes
and the physics step (`step_envs`, which depends on the task alone) once per task and batch shape.

Plan following (the original's controller: clvrai/mopa-rl, `env/base.py` `_get_control` and
`env/pusher/pusher_obstacle.py`): while an env follows a planner path,
the desired joints carry over from step to step, `q_des,k = q_des,k-1 + clip(w_k - q_k, +-dq_step)`
with `q_des,-1` = the measured joints at the decision and `q_k` the measured joints before step k
(`plan_follow_target`). This compensates the arm's lag behind the path. The Sawyer tasks clip the
increment, 2D Push does not (`Env.PLAN_INCREMENT_CLIP`), and 2D Push's integral term takes q_des,k-1 as
its reference, as the original's `prev_state`. Measured (tests/envs/test_plan_following.py): Sawyer
joints moving below dq_step per waypoint end within ~0.008 rad of the path's end (0.007-0.039 rad
without the rule), but a joint moving a full dq_step per waypoint (the fastest joint of a path resampled
at dq_step) gets the clipped increment every step and still ends ~0.044 rad short, as in the original;
2D Push (no clip) ends within 0.01 rad. Direct actions (one waypoint) and SAC Large's sub-steps (executed as
direct actions in the original) target their waypoint as given.

Differences from the original, on purpose:
- A failed plan (the planner found no path; or, with a path buffer shorter than the horizon, a path
  longer than the buffer, see `planner_link.pack_plans`) executes one env step that holds the current joints and, on
  Sawyer Lift, the fingers (gripper command
  0: "hold where they are"), where the original advanced the episode counter without simulating
  anything; the stored transition is the same (s, u, r, s', H = 1), u being the policy's action.
- Sawyer Lift's gripper command of the decision is applied on every waypoint of a planned path (the
  original held the fingers at their plan-start positions, which drops a grasped can; with
  grasp-aware planning the paper intends the object to be carried). Reused sub-segments are labelled
  with that executed command (the original labelled them 0, its plan-time finger difference).
- Time-limit truncation bootstraps (`done` = success only) unless `timeout_terminal` reproduces the
  original's terminal timeouts.
- No path is cut: the trainer sizes the path buffer to the episode horizon by default, so a path ends
  by its last waypoint or by the episode's time limit, as in the original.

The systems differ only in their action mode (`mopa_jax.action_modes`, which describes each one): what u
means, how a decision routes (direct target, planner goal, gripper), the warm-up action, the H stored and the
labels of reused segments. `RolloutSpec.mode` holds it; the collector calls its methods and has no
per-algorithm switch.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import Mesh

from mopa_jax.action_modes import ActionMode
from mopa_jax.action_space import ActionSpace
from mopa_jax.agents.networks import Params, SACNetworks
from mopa_jax.envs.base import Env, EnvState, autoreset_step, batch_reset, expiring_state
from mopa_jax.parallel import split_leading
from mopa_jax.replay import Transition, reuse_segments

ACT, WAIT, FOLLOW, IDLE = 0, 1, 2, 3


@dataclass(frozen=True)
class RolloutSpec:
    """Static settings of the collector.

    Attributes:
      mode: the algorithm's action mode (`action_modes`): routing, warm-up action, stored H, reuse labels.
      gamma: discount inside options.
      max_path_len: longest path (waypoints) an env can hold; the trainer sizes it to the horizon by default,
        which no env can execute past (`planner_link.pack_plans`).
      reuse_m: reused sub-segments per planner path (M); used only by a mode with the planner.
      timeout_terminal: store time-limit ends as terminal (the original's quirk).
    """

    mode: ActionMode
    gamma: float = 0.99
    max_path_len: int = 64
    reuse_m: int = 15
    timeout_terminal: bool = False

    @property
    def space(self) -> ActionSpace:
        """The mode's joint action space (dq_step, dq_mp, omega)."""
        return self.mode.space

    @property
    def action_size(self) -> int:
        """Length of the policy output (the mode's)."""
        return self.mode.action_size

    @property
    def reused_per_path(self) -> int:
        """Reused sub-segments stored per finished planner path: M for a mode with the planner, else 0."""
        return self.reuse_m if self.mode.uses_planner else 0


@struct.dataclass
class RolloutState:
    """Per-env collector state; every field has a leading (num_envs,) axis except `key`."""

    env: EnvState
    mode: jax.Array            # (N,) int32: ACT / WAIT / FOLLOW / IDLE
    path: jax.Array            # (N, L + 1, dof): row 0 = start joints, rows 1.. = waypoints
    path_len: jax.Array        # (N,) int32 waypoints to execute (>= 1)
    path_pos: jax.Array        # (N,) int32 waypoints executed so far
    from_planner: jax.Array    # (N,) bool: the current path came from the planner
    q_des: jax.Array           # (N, dof) desired joints of the last step (carried over along a planner path)
    gripper: jax.Array         # (N, gripper_dim) raw gripper command of the current decision (0 after a failed plan)
    option_obs: jax.Array      # (N, obs) observation at the decision
    option_action: jax.Array   # (N, A) the policy output u
    option_return: jax.Array   # (N,) sum_k gamma^k r_k so far
    seg_obs: jax.Array         # (N, L + 1, obs): obs before / after each waypoint
    seg_reward: jax.Array      # (N, L)
    seg_done: jax.Array        # (N, L) terminal flag of each step
    ep_return: jax.Array       # (N,) undiscounted episode return so far
    ep_contact: jax.Array      # (N,) summed per-step contact force
    ep_length: jax.Array       # (N,) env steps
    ep_decisions: jax.Array    # (N,) policy decisions
    ep_planner: jax.Array      # (N,) decisions that went to the planner
    key: jax.Array


@struct.dataclass
class PlanRequests:
    """Planner requests of one `decide`, fixed shape: rows where `mask` is set are real."""

    mask: jax.Array    # (N,) bool
    qpos: jax.Array    # (N, nq) full qpos of the env
    goal: jax.Array    # (N, dof) goal robot joints (clipped into limits)
    attach: jax.Array  # (N,) bool: the task's object is held (grasp-aware planning)


@struct.dataclass
class EpisodeStats:
    """Episodes that ended in one `advance` (rows where `mask` is set)."""

    mask: jax.Array
    success: jax.Array
    ret: jax.Array
    length: jax.Array
    contact_force: jax.Array   # mean per-step contact force of the episode
    planner_fraction: jax.Array


@struct.dataclass
class StepOutput:
    """What one `advance` produced: transitions (with validity masks) and counters."""

    option: Transition          # (N,) option transitions
    option_mask: jax.Array      # (N,)
    reused: Transition          # (N * M,) reused sub-segments
    reused_mask: jax.Array      # (N * M,)
    episodes: EpisodeStats
    env_steps: jax.Array        # () envs that stepped
    stored: jax.Array           # () transitions stored
    stored_planner: jax.Array   # () of which planner options (successful or failed plans)
    stored_reused: jax.Array    # () of which reused sub-segments
    contact_overflow: jax.Array  # () stepping envs whose step may have dropped a contact (lean model's budget full)
    option_planner: jax.Array   # (N,) option_mask rows whose option came from the planner (H = option.steps)


def init_rollout(env: Env, spec: RolloutSpec, key: jax.Array, num_envs: int) -> RolloutState:
    """Reset `num_envs` envs, all waiting for a decision (`batch_reset`, then `rollout_of`)."""
    key, reset_key = jax.random.split(key)
    return rollout_of(env, spec, batch_reset(env, reset_key, num_envs), key)


def rollout_of(env: Env, spec: RolloutSpec, env_state: EnvState, key: jax.Array) -> RolloutState:
    """The rollout state of the freshly reset batch `env_state`: every env waiting for a decision.

    The trainer compiles this apart from the reset (`compile_reset`, which runs through the task's physics step,
    shared by every algorithm), so each configuration compiles only these zeros.
    """
    n, length = env_state.step_count.shape[0], spec.max_path_len
    zeros_f = jnp.zeros((n,), jnp.float32)
    zeros_i = jnp.zeros((n,), jnp.int32)
    return RolloutState(
        env=env_state, mode=zeros_i, path=jnp.zeros((n, length + 1, env.dof), jnp.float32),
        path_len=jnp.ones((n,), jnp.int32), path_pos=zeros_i, from_planner=jnp.zeros((n,), bool),
        q_des=jnp.zeros((n, env.dof), jnp.float32), gripper=jnp.zeros((n, env.gripper_dim), jnp.float32),
        option_obs=jnp.zeros((n, env.obs_size), jnp.float32),
        option_action=jnp.zeros((n, spec.action_size), jnp.float32), option_return=zeros_f,
        seg_obs=jnp.zeros((n, length + 1, env.obs_size), jnp.float32),
        seg_reward=jnp.zeros((n, length), jnp.float32), seg_done=jnp.zeros((n, length), jnp.float32),
        ep_return=zeros_f, ep_contact=zeros_f, ep_length=zeros_i, ep_decisions=zeros_i, ep_planner=zeros_i,
        key=key,
    )


@functools.lru_cache(maxsize=64)
def compile_reset(env: Env, mesh: Mesh) -> Callable[[jax.Array], EnvState]:
    """Keys (N, 2) -> a batch of N fresh `EnvState`s, the env axis split over `mesh`: `reset_envs` of the keys
    with the time limit `env.horizon` (bound as data), computed by the task's compiled physics step.

    The step auto-resets a state that reaches its time limit, and the new episode of a state with key k is
    `env.reset(k)` (`envs.base.autoreset_step`); so the reset steps N placeholder states that expire at that step
    (`envs.base.expiring_state`) through `compile_step_envs` and resets the fields that describe the step (reward,
    done, ...). No MJX program of its own is traced or compiled: only the placeholders and the field reset, two
    small programs (an MJX reset program would be one more compile of the task's model). One `BatchReset`
    per physics (`Env.physics_env`) and mesh, shared like `compile_step_envs`.
    """
    return functools.partial(_batch_reset(env.physics_env, mesh), time_limit=jnp.int32(env.horizon))


@dataclass(frozen=True)
class BatchReset:
    """(keys (N, 2), time_limit) -> N fresh `EnvState`s through the compiled physics step (`compile_reset`).

    Attributes:
      placeholders: jitted (keys, time_limit) -> the inputs of `step`: N expiring states and their (held)
        targets, stepping flags and controller references.
      step: the task's compiled `step_envs`.
      clear: jitted: the stepped batch with the fields of a fresh state (`cleared_step_fields`).
    """

    placeholders: Callable[[jax.Array, jax.Array], tuple]
    step: Callable[..., tuple[EnvState, EnvState]]
    clear: Callable[[EnvState], EnvState]

    def __call__(self, keys: jax.Array, time_limit: jax.Array) -> EnvState:
        return self.clear(self.step(*self.placeholders(keys, time_limit))[0])


@functools.lru_cache(maxsize=64)
def _batch_reset(env: Env, mesh: Mesh) -> BatchReset:
    split = split_leading(mesh)
    return BatchReset(placeholders=jax.jit(functools.partial(expiring_batch, env), out_shardings=split),
                      step=compile_step_envs(env, mesh),
                      clear=jax.jit(cleared_step_fields, out_shardings=split))


def expiring_batch(env: Env, keys: jax.Array, time_limit: jax.Array
                   ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array]:
    """`step_envs`' inputs that reset the batch: an `expiring_state` per key, each holding its (qpos0) joints."""
    states = jax.vmap(expiring_state, in_axes=(None, 0, None))(env, keys, time_limit)
    q = robot_q(env, states)
    target = jnp.concatenate([q, jnp.zeros((q.shape[0], env.gripper_dim), q.dtype)], axis=1)
    return states, target, jnp.ones((q.shape[0],), bool), q


def cleared_step_fields(state: EnvState) -> EnvState:
    """A batch auto-reset by its last step, with the fields that described that step as `reset` sets them: reward,
    contact force 0, done / truncated / success / contact overflow False, final_obs = obs."""
    zero = jnp.zeros_like(state.reward)
    false = jnp.zeros_like(state.done)
    return state.replace(final_obs=state.obs, reward=zero, done=false, truncated=false, success=false,
                         contact_force=jnp.zeros_like(state.contact_force),
                         contact_overflow=jnp.zeros_like(state.contact_overflow))


def reset_envs(env: Env, keys: jax.Array, time_limit: jax.Array) -> EnvState:
    """Fresh episodes of `time_limit` steps, one per key (keys (N, 2)): the values `compile_reset` computes."""
    return jax.vmap(env.reset, in_axes=(0, None))(keys, time_limit)


def robot_q(env: Env, env_state: EnvState) -> jax.Array:
    """(N, dof) robot joint positions of a batch."""
    return env_state.mjx_data.qpos[:, env.robot_qpos_ids]


def sample_actions(spec: RolloutSpec, networks: SACNetworks, obs: jax.Array, policy_params: Params, key: jax.Array,
                   random_actions: jax.Array | bool = False, deterministic: bool = False) -> jax.Array:
    """Policy outputs u (N, spec.action_size) for observations `obs` (N, obs_size): the mode's warm-up action
    (u ~ U[-1, 1]) where `random_actions`, else tanh(mean) with `deterministic`, else a policy sample.

    `random_actions` is data (a () bool on the device: the trainer's warm-up flag, `programs.RunStats.warmup`), so
    one program serves the warm-up and the policy; `deterministic` (static) picks tanh(mean) over a sample.
    """
    key_random, key_policy = jax.random.split(key)
    if deterministic:
        policy = networks.deterministic_action(policy_params, obs)
    else:
        policy = networks.sample_action(policy_params, obs, key_policy)[0]
    return jnp.where(random_actions, spec.mode.random_action(key_random, obs.shape[0]), policy)


def sample_policy_groups(spec: RolloutSpec, networks: SACNetworks, obs: jax.Array, stacked_params: Params,
                         key: jax.Array, group_size: int, deterministic: bool = False) -> jax.Array:
    """Policy outputs u (N, spec.action_size) of K policies at once: rows [k * group_size, (k + 1) * group_size)
    act with policy k of `stacked_params` (every leaf with a leading (K,) axis), the rows past K * group_size get
    zeros (they evaluate no policy: `IDLE`). `sample_actions` without warm-up, vmapped over the K groups; one
    policy (K = 1) samples with `key` itself, so it draws what `sample_actions` draws for those rows.
    """
    num_policies = jax.tree.leaves(stacked_params)[0].shape[0]
    used = num_policies * group_size
    groups = obs[:used].reshape((num_policies, group_size) + obs.shape[1:])
    keys = key[None] if num_policies == 1 else jax.random.split(key, num_policies)
    u = jax.vmap(lambda p, o, k: sample_actions(spec, networks, o, p, k, deterministic=deterministic))(
        stacked_params, groups, keys)
    u = u.reshape((used,) + u.shape[2:])
    return jnp.concatenate([u, jnp.zeros((obs.shape[0] - used,) + u.shape[1:], u.dtype)], axis=0)


def idle_from(rs: RolloutState, first_idle: jax.Array) -> RolloutState:
    """`rs` with the envs from index `first_idle` on set `IDLE` (an evaluation batch's unused rows)."""
    n = rs.mode.shape[0]
    return rs.replace(mode=jnp.where(jnp.arange(n) < first_idle, rs.mode, IDLE))


def route_decisions(env: Env, spec: RolloutSpec, rs: RolloutState, u: jax.Array) -> tuple[RolloutState, PlanRequests]:
    """Turn the envs in ACT mode's actions `u` into direct paths (one waypoint) or planner requests
    (`ActionMode.route`)."""
    obs = rs.env.obs
    acting = rs.mode == ACT
    q = robot_q(env, rs.env)
    planner, direct_target, goal, gripper = spec.mode.route(env, rs.env.mjx_data, u, acting, q)
    direct = acting & ~planner

    path = rs.path.at[:, 0].set(jnp.where(acting[:, None], q, rs.path[:, 0]))
    path, path_len = spec.mode.direct_path(path, jnp.where(acting, 1, rs.path_len), direct, q, direct_target, goal)
    sel = acting[:, None]
    rs = rs.replace(
        mode=jnp.where(direct, FOLLOW, jnp.where(planner, WAIT, rs.mode)),
        path=path,
        path_len=path_len,
        path_pos=jnp.where(acting, 0, rs.path_pos),
        from_planner=jnp.where(acting, planner, rs.from_planner),
        gripper=jnp.where(sel, gripper, rs.gripper),
        option_obs=jnp.where(sel, obs, rs.option_obs),
        option_action=jnp.where(sel, u, rs.option_action),
        option_return=jnp.where(acting, 0.0, rs.option_return),
        seg_obs=rs.seg_obs.at[:, 0].set(jnp.where(sel, obs, rs.seg_obs[:, 0])),
        ep_decisions=rs.ep_decisions + acting.astype(jnp.int32),
        ep_planner=rs.ep_planner + planner.astype(jnp.int32),
    )
    # Grasp-aware planning: tasks with a graspable object report a "grasped" term (Sawyer Lift).
    attach = rs.env.reward_terms.get("grasped", jnp.zeros(acting.shape, jnp.float32)) > 0.5
    return rs, PlanRequests(mask=planner, qpos=rs.env.mjx_data.qpos, goal=goal, attach=attach)


def receive_plans(rs: RolloutState, env_ids: jax.Array, paths: jax.Array, lengths: jax.Array) -> RolloutState:
    """Install planner paths: `env_ids` (P,) (rows with id >= N are padding), `paths` (P, L + 1, dof), `lengths` (P,).

    A length of 0 marks a failed plan: its path must be the hold [start, start]; it takes one env step
    with the gripper command set to 0, so that nothing moves (the original simulated nothing).
    """
    n = rs.mode.shape[0]
    valid = env_ids < n
    idx = jnp.where(valid, env_ids, n)
    failed = (lengths < 1)[:, None]
    gripper = jnp.where(failed, 0.0, rs.gripper[jnp.minimum(idx, n - 1)])
    return rs.replace(
        mode=rs.mode.at[idx].set(FOLLOW, mode="drop"),
        path=rs.path.at[idx].set(paths.astype(jnp.float32), mode="drop"),
        path_len=rs.path_len.at[idx].set(jnp.maximum(lengths, 1).astype(jnp.int32), mode="drop"),
        path_pos=rs.path_pos.at[idx].set(0, mode="drop"),
        gripper=rs.gripper.at[idx].set(gripper, mode="drop"),
    )


def plan_follow_target(env: Env, q: jax.Array, waypoint: jax.Array, q_prev: jax.Array) -> jax.Array:
    """The original's plan-following target: `q_prev + clip(waypoint - q, +-dq_step)` (no clip on 2D Push).

    `q` the measured joints, `waypoint` the path's next waypoint, `q_prev` the previous step's desired
    joints (the measured ones at a plan's first step); all (..., dof). Returns the desired joints (..., dof).
    """
    increment = waypoint - q
    if env.PLAN_INCREMENT_CLIP:
        increment = jnp.clip(increment, -env.dq_step, env.dq_step)
    return q_prev + increment


def step_targets(env: Env, spec: RolloutSpec, rs: RolloutState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The step's targets: (target (N, dof + gripper_dim), stepping (N,), q_ref (N, dof)).

    The joint target is the next waypoint for a direct path, `plan_follow_target` for a planner path
    (module docstring); then the gripper command. `q_ref` is the controller's reference (`Env.step`): the
    previous desired joints along a planner path, else the measured joints.
    """
    rows = jnp.arange(rs.mode.shape[0])
    waypoint = rs.path[rows, jnp.minimum(rs.path_pos + 1, spec.max_path_len)]
    q = robot_q(env, rs.env)
    q_ref = jnp.where((rs.from_planner & (rs.path_pos > 0))[:, None], rs.q_des, q)
    joints = jnp.where(rs.from_planner[:, None], plan_follow_target(env, q, waypoint, q_ref), waypoint)
    return jnp.concatenate([joints, rs.gripper], axis=-1), rs.mode == FOLLOW, q_ref


def step_envs(env: Env, env_state: EnvState, target: jax.Array, stepping: jax.Array,
              q_ref: jax.Array) -> tuple[EnvState, EnvState]:
    """Auto-resetting env step of the envs where `stepping`, towards `target` with controller reference `q_ref`
    (`step_targets`); returns (the new batch state, the step's results).

    Envs not stepping keep their state in the first output; the second holds every env's step (reward,
    done, final_obs, ...; its `mjx_data` is dropped, None), of which only the stepping rows are used.
    """
    n = stepping.shape[0]
    stepped = jax.vmap(lambda s, t, r: autoreset_step(env, s, t, r))(env_state, target, q_ref)
    new_state = jax.tree.map(
        lambda new, old: jnp.where(stepping.reshape((n,) + (1,) * (new.ndim - 1)), new, old), stepped, env_state)
    return new_state, stepped.replace(mjx_data=None)


def compile_step_envs(env: Env, mesh: Mesh) -> Callable[..., tuple[EnvState, EnvState]]:
    """`step_envs` of `env` under `jax.jit`, the env axis split over `mesh`: the one physics program of a task.

    The result takes (env_state, target, stepping, q_ref) and returns (new batch state, the step's results).

    Training, evaluation, the Gymnasium vector env, the benchmarks and the tests all step a task through
    this function, so each (task, batch size) compiles once and the persistent compilation cache serves the
    same program to every later user (its key includes the jitted function's name and shardings). Within a
    process the jitted function itself is shared (one per physics, `Env.physics_env`, and mesh: `envs.make`
    returns one object per task configuration, and horizons share one), so it is traced once, not once per
    caller: an MJX step takes 10-40 s to trace on a 2-core CPU. Inputs committed to another sharding of
    `mesh` are refused by jit: give them the env-axis split.
    """
    return _compile_step_envs(env.physics_env, mesh)


@functools.lru_cache(maxsize=64)
def _compile_step_envs(env: Env, mesh: Mesh) -> Callable[..., tuple[EnvState, EnvState]]:
    split = split_leading(mesh)
    # Explicit input shardings: every caller gets the same program (and cache key) however it placed its inputs.
    return jax.jit(functools.partial(step_envs, env), in_shardings=(split,) * 4, out_shardings=(split, None))


def finish_step(env: Env, spec: RolloutSpec, rs: RolloutState, env_state: EnvState, stepped: EnvState,
                key: jax.Array) -> tuple[RolloutState, StepOutput]:
    """The bookkeeping of one `advance` after the physics: the step's reward joins the option's return and its
    segment record (`_record_step`); an option whose path ended (or whose episode ended) is finished: its transition,
    and for a planner option the reused segments of its path (`_reused_transitions`); an env whose episode ended
    reports it (`EpisodeStats`) and restarts its episode sums.

    `env_state` / `stepped` are `step_envs`' outputs for `rs`.
    """
    stepping = rs.mode == FOLLOW
    target, _, _ = step_targets(env, spec, rs)  # the desired joints of this step, carried to the next one
    q_des = jnp.where(stepping[:, None], target[:, : env.dof], rs.q_des)

    reward = jnp.where(stepping, stepped.reward, 0.0)
    ended = stepping & stepped.done
    terminal = ended if spec.timeout_terminal else ended & ~stepped.truncated
    option_return = rs.option_return + jnp.where(stepping, spec.gamma ** rs.path_pos.astype(jnp.float32) * reward, 0.0)
    seg_obs, seg_reward, seg_done = _record_step(spec, rs, stepping, stepped.final_obs, reward, terminal)
    pos = rs.path_pos + stepping.astype(jnp.int32)  # waypoints executed
    finished = stepping & ((pos >= rs.path_len) | stepped.done)

    option = Transition(obs=rs.option_obs, action=rs.option_action, reward=option_return,
                        next_obs=stepped.final_obs, done=terminal.astype(jnp.float32),
                        steps=spec.mode.stored_steps(pos).astype(jnp.float32))
    option_planner = finished & rs.from_planner
    key, reuse_key = jax.random.split(key)
    reused, reused_mask = _reused_transitions(env, spec, (seg_obs, seg_reward, seg_done), rs.path, pos, rs.gripper,
                                              option_planner, env_state, reuse_key, option)

    ep_return = rs.ep_return + reward
    ep_contact = rs.ep_contact + jnp.where(stepping, stepped.contact_force, 0.0)
    ep_length = rs.ep_length + stepping.astype(jnp.int32)
    episodes = EpisodeStats(
        mask=ended, success=stepped.success & ended, ret=ep_return, length=ep_length,
        contact_force=ep_contact / jnp.maximum(ep_length, 1),
        planner_fraction=rs.ep_planner / jnp.maximum(rs.ep_decisions, 1),
    )

    def restart(x):
        return jnp.where(ended, jnp.zeros_like(x), x)

    rs = rs.replace(
        env=env_state, mode=jnp.where(finished, ACT, rs.mode), path_pos=pos, q_des=q_des, option_return=option_return,
        seg_obs=seg_obs, seg_reward=seg_reward, seg_done=seg_done,
        ep_return=restart(ep_return), ep_contact=restart(ep_contact), ep_length=restart(ep_length),
        ep_decisions=restart(rs.ep_decisions), ep_planner=restart(rs.ep_planner), key=key,
    )
    stored = jnp.sum(finished) + jnp.sum(reused_mask)
    return rs, StepOutput(option=option, option_mask=finished, reused=reused, reused_mask=reused_mask,
                          episodes=episodes, env_steps=jnp.sum(stepping), stored=stored,
                          stored_planner=jnp.sum(option_planner), stored_reused=jnp.sum(reused_mask),
                          contact_overflow=jnp.sum(stepping & stepped.contact_overflow),
                          option_planner=option_planner)


def _record_step(spec: RolloutSpec, rs: RolloutState, stepping: jax.Array, next_obs: jax.Array, reward: jax.Array,
                 terminal: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The option's segment record (`RolloutState.seg_obs` / `seg_reward` / `seg_done`) with the step at waypoint
    `path_pos` written for the stepping envs: the observation after it, its reward and terminal flag (what
    `replay.reuse_segments` cuts the path's sub-segments from)."""
    rows = jnp.arange(rs.mode.shape[0])
    slot = jnp.minimum(rs.path_pos, spec.max_path_len - 1)
    seg_obs = rs.seg_obs.at[rows, slot + 1].set(jnp.where(stepping[:, None], next_obs, rs.seg_obs[rows, slot + 1]))
    seg_reward = rs.seg_reward.at[rows, slot].set(jnp.where(stepping, reward, rs.seg_reward[rows, slot]))
    seg_done = rs.seg_done.at[rows, slot].set(
        jnp.where(stepping, terminal.astype(jnp.float32), rs.seg_done[rows, slot]))
    return seg_obs, seg_reward, seg_done


def _reused_transitions(env: Env, spec: RolloutSpec, record: tuple[jax.Array, jax.Array, jax.Array],
                        paths: jax.Array, executed: jax.Array, gripper: jax.Array, planner_done: jax.Array,
                        env_state: EnvState, key: jax.Array, option: Transition) -> tuple[Transition, jax.Array]:
    """The reused sub-segment transitions of every env's path (paper Sec. 3.3, `replay.reuse_segments`), flat
    (N * M rows) with their mask: valid only for the envs whose planner option finished (`planner_done`).
    `record` is the segment record of this step (`_record_step`), `executed` the waypoints executed of `paths`,
    `gripper` the command executed on every waypoint. With M = 0 (no reuse), empty (`option`'s layout).
    """
    n, m = executed.shape[0], spec.reused_per_path
    if m == 0:
        return jax.tree.map(lambda x: x[:0], option), jnp.zeros((0,), bool)

    def segments_of_path(seg_obs, seg_reward, seg_done, path, length, path_key, data, path_gripper):
        # `path_gripper` is the segments' gripper label; `data`, any state of the env, the IK labels' template
        # (they need only the robot's kinematics).
        return reuse_segments(seg_obs, seg_reward, seg_done, path, length, path_key, m, spec.space, spec.gamma,
                              require_planner=spec.mode.reuse_requires_planner,
                              segment_action=spec.mode.segment_action(env, data, path_gripper))

    reused, mask = jax.vmap(segments_of_path)(*record, paths, executed, jax.random.split(key, n),
                                              env_state.mjx_data, gripper)
    mask = mask & planner_done[:, None]
    return jax.tree.map(lambda x: x.reshape((n * m,) + x.shape[2:]), reused), mask.reshape(-1)

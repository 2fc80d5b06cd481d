"""Device ring-buffer replay of SMDP transitions, and reuse of motion-plan sub-segments.

A transition is ``(obs, action, reward, next_obs, done, steps)`` where ``steps`` is the option
length H used in the semi-MDP target ``gamma**H`` (paper Alg. 1); H = 1 for a direct step or a planner
failure. ``reuse_segments`` builds the extra transitions of paper Sec. 3.4 and Alg. 1 ("Reuse motion plan
trajectories"; appendix A.1) with fixed shapes, sampled as the original code does (clvrai/mopa-rl,
`rl/mopa_rollouts.py`).

Brax style: ``ReplayBuffer`` holds only static facts; all data lives in a ``ReplayState``
pytree that the pure ``init`` / ``insert`` / ``sample`` take and return. Inserts take a
fixed-size batch plus a validity mask so that shapes stay static under ``jit``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from mopa_jax.action_space import ActionSpace, inverse_rescale_action, needs_planner


@struct.dataclass
class Transition:
    """One SMDP transition (or a batch of them, with leading dims on every field).

    Attributes:
      obs: ``(obs_size,)`` f32 observation before the action.
      action: ``(action_dim,)`` f32 policy output ``u`` (not the rescaled displacement).
      reward: ``()`` f32, discounted sum of rewards over the option.
      next_obs: ``(obs_size,)`` f32 observation after the option.
      done: ``()`` f32, 1 for a true terminal only (timeouts are not terminal unless the
        trainer chooses to reproduce the original's quirk: clvrai/mopa-rl, `env/base.py`, ends an episode at
        `max_episode_steps` as a terminal).
      steps: ``()`` f32, the option length H (>= 1).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    steps: jax.Array


@struct.dataclass
class ReplayState:
    """``data`` fields have leading dim ``capacity``; rows ``[0, size)`` are filled."""

    data: Transition
    insert_pos: jax.Array  # () int32, next row to write
    size: jax.Array  # () int32, number of stored rows (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


@dataclass(frozen=True)
class ReplayBuffer:
    """Static facts about a replay buffer: capacity and per-transition shapes."""

    capacity: int
    obs_size: int
    action_size: int

    def __post_init__(self):
        for name in ("capacity", "obs_size", "action_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    def example_transition(self) -> Transition:
        """A zero transition with the per-item shapes and dtypes."""
        obs = jnp.zeros((self.obs_size,), jnp.float32)
        scalar = jnp.zeros((), jnp.float32)
        return Transition(
            obs=obs,
            action=jnp.zeros((self.action_size,), jnp.float32),
            reward=scalar,
            next_obs=obs,
            done=scalar,
            steps=scalar,
        )


def init(buffer: ReplayBuffer) -> ReplayState:
    """An empty replay: zero data of leading dim ``capacity``."""
    data = jax.tree.map(
        lambda x: jnp.zeros((buffer.capacity,) + x.shape, x.dtype), buffer.example_transition()
    )
    return ReplayState(data=data, insert_pos=jnp.int32(0), size=jnp.int32(0))


def insert(replay: ReplayState, batch: Transition, mask: jax.Array | None = None) -> ReplayState:
    """Append the rows of ``batch`` selected by ``mask``, wrapping around at capacity.

    Valid rows are written contiguously in order, starting at ``insert_pos``; masked-out rows are
    neither stored nor counted (they get an out-of-range index and are dropped by the scatter).

    Args:
      replay: current state.
      batch: ``Transition`` with leading dim ``B`` (``B <= capacity``, static).
      mask: ``(B,)`` bool/0-1, which rows are real; ``None`` means all.
    Returns:
      The updated state.
    """
    capacity = replay.capacity
    num_rows = batch.reward.shape[0]
    if num_rows > capacity:
        raise ValueError(f"insert batch size ({num_rows}) must be <= capacity ({capacity})")
    valid = jnp.ones((num_rows,), bool) if mask is None else mask.astype(bool)
    offsets = jnp.cumsum(valid.astype(jnp.int32)) - 1
    dest = jnp.where(valid, (replay.insert_pos + offsets) % capacity, capacity)
    data = jax.tree.map(
        lambda store, rows: store.at[dest].set(rows.astype(store.dtype), mode="drop"),
        replay.data,
        batch,
    )
    count = jnp.sum(valid.astype(jnp.int32))
    return replay.replace(
        data=data,
        insert_pos=(replay.insert_pos + count) % capacity,
        size=jnp.minimum(replay.size + count, capacity),
    )


def sample(replay: ReplayState, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample with replacement over the stored rows, leading dim ``batch_size``.

    Stored rows are always ``[0, size)`` (writes start at 0 and are contiguous). On an empty
    replay this returns copies of the zero row 0; callers should not sample before warm-up.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(replay.size, 1))
    return jax.tree.map(lambda x: x[idx], replay.data)


SegmentAction = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
"""``(waypoints (Hmax + 1, dof), start (m,), goal (m,)) -> (action (m, A), calls_planner (m,))``."""


def joint_segment_action(waypoints: jax.Array, start: jax.Array, goal: jax.Array, space: ActionSpace,
                         gripper: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """The joint-space action ``f^-1(w_goal - w_start)`` of segments and whether it plans.

    The gripper entries are ``gripper`` ``(gripper_dim,)``, the raw command executed on every step of the
    path (default 0); see `reuse_segments`.
    """
    delta = waypoints[goal] - waypoints[start]
    grip = jnp.zeros((space.gripper_dim,), delta.dtype) if gripper is None else jnp.asarray(gripper, delta.dtype)
    delta = jnp.concatenate([delta, jnp.broadcast_to(grip, delta.shape[:-1] + (space.gripper_dim,))], axis=-1)
    action = inverse_rescale_action(delta, space)
    return action, needs_planner(action, space)


def reuse_segments(
    obs: jax.Array,
    rewards: jax.Array,
    dones: jax.Array,
    waypoints: jax.Array,
    n_exec: jax.Array,
    key: jax.Array,
    m: int,
    space: ActionSpace,
    gamma: float,
    include_pre_plan_start: bool = True,
    require_planner: bool = True,
    segment_action: SegmentAction | None = None,
    gripper: jax.Array | None = None,
) -> tuple[Transition, jax.Array]:
    """Up to ``m`` reused sub-segment transitions of one executed motion plan (paper Sec. 3.3).

    Indexing: ``obs[0]`` is the pre-plan observation s_t and ``obs[k]`` the observation after
    executing ``k`` waypoints; ``rewards[i]`` / ``dones[i]`` belong to the step ``obs[i] ->
    obs[i+1]``; ``waypoints[0]`` is the start joint state and ``waypoints[k]`` the k-th planned
    waypoint. Segment ``(n, k)``, ``0 <= n < k <= n_exec``, gives the transition
    ``(obs[n], f^-1(w_k - w_n), sum_{i=n}^{k-1} gamma^(i-n) r_i, obs[k], dones[k-1], H = k - n)``
    whose gripper entries are ``gripper``, the raw command the collector executed on every step of the
    path (Sawyer Lift: the decision's own command, `rollout`), so the label is the action that was run.
    (The original held the fingers at their plan-start values during a plan and labelled segments with
    the passive finger difference, 0; our collector applies the decision's command on every waypoint.)

    Sampling follows the original (clvrai/mopa-rl, `rl/mopa_rollouts.py`): ``min(n_exec, m)`` draws of
    ``n ~ U{n_min, ..., n_exec - 1}``, ``k ~ U{n + 1, ..., n_exec}``; repeated pairs are
    dropped through the mask; a draw is kept only if its action would itself call the planner
    (``needs_planner``) and ``all |u'| <= 1``; nothing is kept unless ``n_exec > 3``.

    Difference from the original: by default ``n_min = 0``, i.e. the pre-plan state s_t may be a
    reused start, following the paper's "any sub-segment of the executed path" (Alg. 1). The
    original never starts at s_t; pass ``include_pre_plan_start=False`` (``n_min = 1``) for that.
    Note that with ``n_min = 0`` the segment ``(0, n_exec)`` can be drawn; its action is the
    planned displacement, which may differ from the stored option's ``u`` (invalid-target
    back-off), so it is kept as a distinct transition.

    Args:
      obs: ``(Hmax + 1, obs_size)`` per-waypoint observations.
      rewards: ``(Hmax,)`` per-step rewards.
      dones: ``(Hmax,)`` per-step terminal flags.
      waypoints: ``(Hmax + 1, joint_dim)`` planned joint waypoints.
      n_exec: ``()`` int, number of executed steps (``<= Hmax``).
      key: PRNG key.
      m: static number of draws (M in the paper).
      space: the action space (``inverse_rescale_action``, routing).
      gamma: discount factor.
      include_pre_plan_start: allow ``n = 0`` (see above).
      require_planner: keep only draws whose action would call the planner; False (every action is planned,
        the no-direct ablation) keeps any draw with ``all |u'| <= 1``.
      segment_action: the policy action of a segment and whether it would call the planner, for action
        spaces other than joint displacements (MoPA-SAC IK, `rollout`); default `joint_segment_action`.
      gripper: ``(gripper_dim,)`` the executed raw gripper command (default 0); used by the default
        ``segment_action`` (a custom one sets its own gripper entries).
    Returns:
      ``(transitions, mask)``: a ``Transition`` batch of leading dim ``m`` and ``(m,)`` bool.
    """
    h_max = rewards.shape[0]
    n_exec = jnp.asarray(n_exec, jnp.int32)
    n_min = 0 if include_pre_plan_start else 1
    key_start, key_goal = jax.random.split(key)
    # Clamp the bounds so that the draws stay in range when there is nothing to sample;
    # such draws are masked out below.
    start = jax.random.randint(key_start, (m,), n_min, jnp.maximum(n_exec, n_min + 1))
    goal = jax.random.randint(key_goal, (m,), start + 1, jnp.maximum(n_exec + 1, start + 2))

    # Discounted reward over [start, goal) as a masked weighted sum (no gamma^-n prefix trick,
    # which loses precision for long paths).
    i = jnp.arange(h_max)[None, :]
    in_segment = (i >= start[:, None]) & (i < goal[:, None])
    weights = jnp.where(in_segment, gamma ** jnp.maximum(i - start[:, None], 0), 0.0)
    reward = jnp.sum(weights * rewards[None, :], axis=-1)

    action_of = segment_action or functools.partial(joint_segment_action, space=space, gripper=gripper)
    action, calls_planner = action_of(waypoints, start, goal)

    draw = jnp.arange(m)
    same_pair = (start[:, None] == start[None, :]) & (goal[:, None] == goal[None, :])
    duplicate = jnp.any(same_pair & (draw[None, :] < draw[:, None]), axis=-1)
    mask = (
        (n_exec > 3)
        & (draw < jnp.minimum(n_exec, m))
        & ~duplicate
        & (calls_planner if require_planner else True)
        & jnp.all(jnp.abs(action) <= 1.0, axis=-1)
    )
    transitions = Transition(
        obs=obs[start].astype(jnp.float32),
        action=action.astype(jnp.float32),
        reward=reward.astype(jnp.float32),
        next_obs=obs[goal].astype(jnp.float32),
        done=dones[goal - 1].astype(jnp.float32),
        steps=(goal - start).astype(jnp.float32),
    )
    return transitions, mask

"""Action modes: what a policy output u means for each of the paper's systems (Sec. 3.2-3.3, the baselines of Sec. 4.2).

An algorithm (`train_config.ALGORITHMS`) is an agent plus an action mode's factory. A mode is a frozen, hashable
dataclass (a jit-static value) that holds the task's joint `ActionSpace` (`space`: dq_step, dq_mp, omega; the
collector reads these numbers from it alone) and answers, for the collector (`mopa_jax.rollout`):

- `action_size`, `discrete_actions` (the agent's one-hot choice, 0 for none), `uses_planner` (a class
  attribute: the planner pool runs, reused segments apply);
- `random_action(key, n)`: the warm-up action (n, action_size);
- `route(env, data, u, acting, q)`: a `Routing` of every env's decision: planner mask, direct joint target,
  planner goal (both clipped into the joint limits), gripper command;
- `direct_path(path, path_len, direct, q, target, goal)`: the device path of a direct decision (default: the
  one waypoint `target`);
- `stored_steps(executed)`: the H stored with a finished option (default: the executed steps);
- `reuse_requires_planner`, `segment_action(env, data, gripper)`: which reused sub-segments of a planner
  path are kept and their action label (`replay.reuse_segments`).

The systems (one class each; `build(env, options)` makes the mode of a run from its `ModeOptions`):
- `MopaJoint` (MoPA-SAC, MoPA-TD3): u maps to f(u) (Eq. 1, `action_space`); max_j |u_j| > omega plans to
  q + f(u), else the env steps to q + clip(f(u), +-dq_step). `direct=False` (the "w/o direct action execution"
  ablation) plans every decision; reused segments then need not exceed omega.
- `DirectJoint` (SAC): q + dq_step * u, never plans.
- `LargeJoint` (SAC Large): the goal q + u * dq_mp (the linear map: omega = dq_step / dq_mp; joint limits
  applied) becomes a device path of ceil(max_j |dq_j| / dq_step) equal sub-steps executed directly (no
  planner, collisions possible), one SMDP transition with its true H (`store_h1` keeps the original's H = 1:
  clvrai/mopa-rl, `rl/rollouts.py`, which stores every split action as one step).
- `DiscreteJoint` (MoPA-SAC Discrete, paper Sec. 4.2): u ⊕ one_hot(k); k = 1 plans to q + f(u) with the linear
  map u * dq_mp (the original's `normal`; its Push script used `piecewise` with omega = 0), k = 0 executes
  dq_step * u directly. Reused segments get k = 1 and are kept when the displacement exceeds dq_step (the
  original compared with omega = 1, so no segment ever passed: a quirk).
- `EndEffector` (SAC IK) and `MopaEndEffector` (MoPA-SAC IK; paper Sec. 4.2): u is an end-effector displacement
  (`mopa_jax.ik`); the device IK gives the joint target q_ik. With the planner, an env plans to q_ik iff some
  |q_ik - q| > dq_step, else it steps to q_ik directly (the scripts' omega equals dq_step; the original passed
  (q_ik - q) / omega through the env's action scaling: clvrai/mopa-rl, `rl/mopa_rollouts.py`); without the
  planner it steps to
  q + clip(q_ik - q, +-dq_step). Reused segments of MoPA-SAC IK paths are labelled with the end-effector
  action that spans them: the IK site's displacement between the two waypoints' forward kinematics
  (`ik.ik_segment_action`), kept if some joint moves more than dq_step and the action is within [-1, 1].
  (The original's Lift and Assembly IK scripts turn reuse on, its Push script leaves it off by a quirk; here
  every task's M applies.)

Every method is a pure function of arrays with a leading batch shape (`...`); `route` of the joint modes
ignores `data`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mopa_jax.action_space import ActionSpace, direct_joint_delta, gripper_command, needs_planner, rescale_action
from mopa_jax.envs.base import Env
from mopa_jax.ik import IK_ACTION_RANGES, IKSpace, batch_joint_targets, ik_segment_action, make_ik_space
from mopa_jax.replay import SegmentAction, joint_segment_action

DISCRETE_SIZE = 2  # MoPA-SAC Discrete's choice: one_hot index 0 = direct, 1 = planner


@dataclass(frozen=True)
class ModeOptions:
    """The run settings a mode's `build` reads (`TrainConfig.mode_options`).

    Attributes:
      task: the task's registry name (the end-effector modes' script action range, `ik.IK_ACTION_RANGES`).
      direct: MoPA executes small actions directly (`--no-direct`: every decision plans).
      store_h1: SAC Large stores H = 1 (`--sac-large-h1`).
      ik_action_range: the end-effector step per unit action; 0 = the original script's.
    """

    task: str = "push2d"
    direct: bool = True
    store_h1: bool = False
    ik_action_range: float = 0.0


class Routing(NamedTuple):
    """One decision per env (`ActionMode.route`)."""

    planner: jax.Array  # (...,) bool: acting and sent to the planner
    target: jax.Array   # (..., dof) joint target of a direct step, within the joint limits
    goal: jax.Array     # (..., dof) planner goal, within the joint limits
    gripper: jax.Array  # (..., gripper_dim) raw gripper command


def joint_space(env: Env, linear: bool = False) -> ActionSpace:
    """The joint action space of `env`'s preset; `linear`: omega = dq_step / dq_mp, i.e. f(u) = u * dq_mp."""
    p = env.preset
    return ActionSpace(joint_dim=env.dof, gripper_dim=env.gripper_dim, dq_step=p.dq_step, dq_mp=p.dq_mp,
                       omega=p.dq_step / p.dq_mp if linear else p.omega)


def _clip_to_limits(env: Env, q: jax.Array) -> jax.Array:
    return jnp.clip(q, env.joint_limits[:, 0], env.joint_limits[:, 1])


def joint_goal(env: Env, space: ActionSpace, u: jax.Array, q: jax.Array) -> jax.Array:
    """q + f(u) on the joints, within the joint limits."""
    return _clip_to_limits(env, q + rescale_action(u, space)[..., : space.joint_dim])


def scaled_step(env: Env, space: ActionSpace, u: jax.Array, q: jax.Array) -> jax.Array:
    """q + dq_step * clip(u, -1, 1) on the joints, within the joint limits (the SAC baselines' direct step)."""
    return _clip_to_limits(env, q + space.dq_step * jnp.clip(u[..., : space.joint_dim], -1.0, 1.0))


def split_large(path: jax.Array, path_len: jax.Array, acting: jax.Array, q: jax.Array, goal: jax.Array,
                dq_step: float) -> tuple[jax.Array, jax.Array]:
    """SAC Large: for acting envs, waypoints q + (k / n)(goal - q), k = 1..n, n = ceil(max_j |goal_j - q_j| / dq_step).

    `path` (N, L + 1, dof), `path_len` (N,), `q` / `goal` (N, dof); n is at least 1 and at most L (checked
    by the trainer's config). Returns the new (path, path_len).
    """
    length = path.shape[1] - 1
    delta = goal - q
    n = jnp.maximum(jnp.ceil(jnp.max(jnp.abs(delta), axis=-1) / dq_step - 1e-6), 1.0)
    n = jnp.minimum(n, length)
    frac = jnp.minimum(jnp.arange(1, length + 1, dtype=jnp.float32)[None, :] / n[:, None], 1.0)
    waypoints = q[:, None, :] + frac[..., None] * delta[:, None, :]
    path = path.at[:, 1:].set(jnp.where(acting[:, None, None], waypoints, path[:, 1:]))
    return path, jnp.where(acting, n.astype(jnp.int32), path_len)


@dataclass(frozen=True)
class ActionMode:
    """The protocol (module docstring) with the joint-action defaults; subclasses are the systems.

    Class attributes (the same on the class, the factory in `train_config.ALGORITHMS`, and on a built mode):
    `uses_planner`: decisions may go to the motion planner (a planner pool runs; reused segments apply);
    `THRESHOLD_ROUTING`: a planner mode that routes by a threshold, so `--no-direct` applies; `SPLITS_LARGE`:
    `--sac-large-h1` applies.
    """

    space: ActionSpace

    uses_planner: ClassVar[bool] = False
    THRESHOLD_ROUTING: ClassVar[bool] = False
    SPLITS_LARGE: ClassVar[bool] = False
    discrete_actions: ClassVar[int] = 0

    @classmethod
    def build(cls, env: Env, options: ModeOptions) -> "ActionMode":
        """The mode of a run on `env` with `options`."""
        raise NotImplementedError

    @classmethod
    def max_direct_steps(cls, dq_step: float, dq_mp: float) -> int:
        """The most waypoints of a direct path (for the path buffer's size check)."""
        return 1

    @property
    def action_size(self) -> int:
        return self.space.action_dim

    @property
    def reuse_requires_planner(self) -> bool:
        """Keep only reused segments whose own action would call the planner."""
        return True

    def random_action(self, key: jax.Array, n: int) -> jax.Array:
        """The warm-up action: u ~ U[-1, 1]^(n, action_size)."""
        return jax.random.uniform(key, (n, self.action_size), minval=-1.0, maxval=1.0)

    def route(self, env: Env, data, u: jax.Array, acting: jax.Array, q: jax.Array) -> Routing:
        """`Routing` of policy outputs `u` (..., action_size) of envs at joints `q` (..., dof); only `acting` envs
        may plan. `data`: the envs' (forward-computed) MJX data, read by the end-effector mode only."""
        raise NotImplementedError

    def direct_path(self, path: jax.Array, path_len: jax.Array, direct: jax.Array, q: jax.Array, target: jax.Array,
                    goal: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Write the waypoints of the `direct` envs' decisions into `path` (N, L + 1, dof) (row 0 already holds
        `q`) and their lengths into `path_len` (N,): by default the one waypoint `target`."""
        return path.at[:, 1].set(jnp.where(direct[:, None], target, path[:, 1])), path_len

    def stored_steps(self, executed: jax.Array) -> jax.Array:
        """H of a finished option that executed `executed` (N,) waypoints."""
        return jnp.maximum(executed, 1)

    def segment_action(self, env: Env, data, gripper: jax.Array) -> SegmentAction:
        """The label of reused segments of one env's path (`replay.SegmentAction`): f^-1 of the joint displacement,
        with the executed gripper command `gripper` (gripper_dim,); `data` that env's MJX data."""
        return functools.partial(joint_segment_action, space=self.space, gripper=gripper)


@dataclass(frozen=True)
class MopaJoint(ActionMode):
    """MoPA-SAC / MoPA-TD3: threshold routing on f(u); `direct=False` plans every decision."""

    direct: bool = True

    uses_planner: ClassVar[bool] = True
    THRESHOLD_ROUTING: ClassVar[bool] = True

    @classmethod
    def build(cls, env: Env, options: ModeOptions) -> "MopaJoint":
        return cls(joint_space(env), direct=options.direct)

    @property
    def reuse_requires_planner(self) -> bool:
        return self.direct

    def route(self, env: Env, data, u: jax.Array, acting: jax.Array, q: jax.Array) -> Routing:
        planner = (acting & needs_planner(u, self.space)) if self.direct else acting
        target = _clip_to_limits(env, q + direct_joint_delta(u, self.space))
        return Routing(planner, target, joint_goal(env, self.space, u, q), gripper_command(u, self.space))


@dataclass(frozen=True)
class DirectJoint(ActionMode):
    """SAC: the direct step q + dq_step * u; never plans (the goal q + f(u) is never requested)."""

    @classmethod
    def build(cls, env: Env, options: ModeOptions) -> "DirectJoint":
        return cls(joint_space(env))

    def route(self, env: Env, data, u: jax.Array, acting: jax.Array, q: jax.Array) -> Routing:
        return Routing(jnp.zeros_like(acting), scaled_step(env, self.space, u, q), joint_goal(env, self.space, u, q),
                       gripper_command(u, self.space))


@dataclass(frozen=True)
class LargeJoint(DirectJoint):
    """SAC Large: q + u * dq_mp (`space` linear) as direct sub-steps of at most dq_step; `store_h1`: store H = 1."""

    store_h1: bool = False

    SPLITS_LARGE: ClassVar[bool] = True

    @classmethod
    def build(cls, env: Env, options: ModeOptions) -> "LargeJoint":
        return cls(joint_space(env, linear=True), store_h1=options.store_h1)

    @classmethod
    def max_direct_steps(cls, dq_step: float, dq_mp: float) -> int:
        return math.ceil(dq_mp / dq_step - 1e-9)

    def direct_path(self, path: jax.Array, path_len: jax.Array, direct: jax.Array, q: jax.Array, target: jax.Array,
                    goal: jax.Array) -> tuple[jax.Array, jax.Array]:
        return split_large(path, path_len, direct, q, goal, self.space.dq_step)

    def stored_steps(self, executed: jax.Array) -> jax.Array:
        return jnp.ones_like(executed) if self.store_h1 else super().stored_steps(executed)


@dataclass(frozen=True)
class DiscreteJoint(ActionMode):
    """MoPA-SAC Discrete: u ⊕ one_hot(k); k = 1 plans to q + u * dq_mp (`space` linear), k = 0 steps dq_step * u."""

    uses_planner: ClassVar[bool] = True
    discrete_actions: ClassVar[int] = DISCRETE_SIZE

    @classmethod
    def build(cls, env: Env, options: ModeOptions) -> "DiscreteJoint":
        return cls(joint_space(env, linear=True))

    @property
    def action_size(self) -> int:
        return self.space.action_dim + DISCRETE_SIZE

    def random_action(self, key: jax.Array, n: int) -> jax.Array:
        """u ~ U[-1, 1] and a uniform choice k."""
        key_u, key_k = jax.random.split(key)
        return jnp.concatenate([
            jax.random.uniform(key_u, (n, self.space.action_dim), minval=-1.0, maxval=1.0),
            jax.nn.one_hot(jax.random.randint(key_k, (n,), 0, DISCRETE_SIZE), DISCRETE_SIZE)], axis=-1)

    def route(self, env: Env, data, u: jax.Array, acting: jax.Array, q: jax.Array) -> Routing:
        u_env = u[..., : self.space.action_dim]
        planner = acting & (u[..., -1] > 0.5)
        return Routing(planner, scaled_step(env, self.space, u_env, q), joint_goal(env, self.space, u_env, q),
                       gripper_command(u_env, self.space))

    def segment_action(self, env: Env, data, gripper: jax.Array) -> SegmentAction:
        """The joint label with the choice k = 1 (a reused segment is a planner action)."""
        joint = super().segment_action(env, data, gripper)

        def action_of(waypoints: jax.Array, start: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
            action, calls_planner = joint(waypoints, start, goal)
            choice = jnp.broadcast_to(jax.nn.one_hot(1, DISCRETE_SIZE), action.shape[:-1] + (DISCRETE_SIZE,))
            return jnp.concatenate([action, choice], axis=-1), calls_planner

        return action_of


@dataclass(frozen=True)
class EndEffector(ActionMode):
    """SAC IK: end-effector actions through the device IK (`ik`), stepped directly by at most dq_step (`space`);
    `MopaEndEffector` adds the planner."""

    ik: IKSpace
    direct: bool = True

    THRESHOLD_ROUTING: ClassVar[bool] = True

    @classmethod
    def build(cls, env: Env, options: ModeOptions) -> "EndEffector":
        """Rotation weight 2 for SAC IK (clvrai/mopa-rl, `rl/rollouts.py`), 1 for MoPA-SAC IK (the default of
        `env/inverse_kinematics.py`); the script's action range unless `options.ik_action_range` sets one."""
        action_range = options.ik_action_range or IK_ACTION_RANGES[(options.task, cls.uses_planner)]
        ik = make_ik_space(env, action_range, rot_weight=1.0 if cls.uses_planner else 2.0)
        return cls(joint_space(env), ik=ik, direct=options.direct)

    @property
    def action_size(self) -> int:
        return self.ik.action_dim

    @property
    def reuse_requires_planner(self) -> bool:
        return self.direct

    def route(self, env: Env, data, u: jax.Array, acting: jax.Array, q: jax.Array) -> Routing:
        return self.route_target(env, batch_joint_targets(env, self.ik, data, u), u, acting, q)

    def route_target(self, env: Env, q_ik: jax.Array, u: jax.Array, acting: jax.Array, q: jax.Array) -> Routing:
        """`route` given the IK joint targets `q_ik` (..., dof) of `u`."""
        dq_step = self.space.dq_step
        dq = q_ik - q
        if not self.uses_planner:
            planner = jnp.zeros_like(acting)
        elif not self.direct:
            planner = acting
        else:
            planner = acting & (jnp.max(jnp.abs(dq), axis=-1) > dq_step)
        target = _clip_to_limits(env, q + jnp.clip(dq, -dq_step, dq_step))
        return Routing(planner, target, _clip_to_limits(env, q_ik), u[..., self.ik.pos_dims + self.ik.rot_dims:])

    def segment_action(self, env: Env, data, gripper: jax.Array) -> SegmentAction:
        """The IK site's displacement between the segment's waypoints (`ik.ik_segment_action`)."""
        return ik_segment_action(env, self.ik, data, self.space.dq_step, gripper)


@dataclass(frozen=True)
class MopaEndEffector(EndEffector):
    """MoPA-SAC IK: `EndEffector` whose env plans to q_ik when some joint moves more than dq_step; `direct=False`
    plans every decision."""

    uses_planner: ClassVar[bool] = True

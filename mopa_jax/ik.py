"""Damped-least-squares inverse kinematics on the device (MJX), for SAC IK and MoPA-SAC IK.

The paper's end-effector baselines (Sec. 4.2) turn a Cartesian action into a joint target by IK; the
original ran dm_control's `qpos_from_site_pose` on a CPU copy of the env (clvrai/mopa-rl,
`env/inverse_kinematics.py`, called from `rl/mopa_rollouts.py`). Here it
is a jitted Gauss-Newton loop on the MJX model, one env at a time (vmap it): each iteration runs
`mjx.kinematics` + `mjx.com_pos` at the current joints, takes the site Jacobian from `mjx.jac` on the
robot's dofs and steps

    dq = J^T (J J^T + lambda I)^-1 e,   |dq| <= max_update_norm,

with e the position error (and the rotation-vector error of the site's orientation),
lambda = `damping` while the error norm exceeds `damping_threshold` (else a tiny `min_damping` instead
of the original's exact least squares), until ``|e_pos| + rot_weight |e_rot| < tolerance`` or
`max_iterations` (the original's values: 100, 0.01, 0.03 above 0.1, max update norm 2, rotation
weight 2 for SAC IK and 1 for MoPA-SAC IK).

Differences from the original, on purpose:
- The joints are clipped into their limits after every iteration (projected Gauss-Newton), not only
  at the end, so the solver searches inside the limits.
- The orientation action is a 3-D rotation vector (axis * angle, composed with the current
  orientation), not a 4-D quaternion "delta" added to the quaternion (whose reorder used the indices
  (3, 0, 1, 1), a quirk); 2D Push has a 2-D (x, y) action and no orientation.
- No "no progress" early exit (a fixed iteration budget is simpler under vmap).
- `make_ik_space` tightens the tolerance to min(0.01, action_range / 10): with the SAC IK scripts'
  ranges (0.01 m on 2D, 0.001 m on Sawyer) every target lies within 0.01 of the current pose, so the
  original's solver returned the current joints unchanged.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math

from mopa_jax.envs.base import Env


@dataclass(frozen=True)
class IKConfig:
    """IK solver settings (defaults: the original's call, clvrai/mopa-rl, `rl/mopa_rollouts.py`, of
    `qpos_from_site_pose` in `env/inverse_kinematics.py`)."""

    max_iterations: int = 100
    tolerance: float = 0.01
    damping: float = 0.03
    damping_threshold: float = 0.1
    min_damping: float = 1e-5
    max_update_norm: float = 2.0
    rot_weight: float = 1.0

    def __post_init__(self):
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        for name in ("tolerance", "min_damping", "max_update_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("damping", "damping_threshold", "rot_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class IKSpace:
    """The end-effector action: `pos_dims` Cartesian entries, `rot_dims` rotation-vector entries, then the
    gripper entries, each in [-1, 1] and scaled by `action_range` (m, rad); targets are clipped to the box."""

    pos_dims: int
    rot_dims: int
    gripper_dim: int
    action_range: float
    box_lo: tuple[float, ...]
    box_hi: tuple[float, ...]
    config: IKConfig = IKConfig()

    def __post_init__(self):
        if self.pos_dims not in (2, 3) or self.rot_dims not in (0, 3):
            raise ValueError(f"pos_dims must be 2 or 3 and rot_dims 0 or 3, got {self.pos_dims}, {self.rot_dims}")
        if not self.action_range > 0:
            raise ValueError(f"action_range must be > 0, got {self.action_range}")
        if len(self.box_lo) != self.pos_dims or len(self.box_hi) != self.pos_dims:
            raise ValueError(f"box_lo / box_hi need {self.pos_dims} entries")

    @property
    def action_dim(self) -> int:
        """Length of the policy output."""
        return self.pos_dims + self.rot_dims + self.gripper_dim


@struct.dataclass
class IKResult:
    """`q` (dof,) robot joints (within limits), `error` () the final weighted error, `iterations` () used."""

    q: jax.Array
    error: jax.Array
    iterations: jax.Array


def ik_site(env: Env) -> int:
    """The IK target site, `Env.ik_site_id`: `fingertip` on 2D Push, `grip_site` on Sawyer (the original's
    `--ik_target`: clvrai/mopa-rl, `config/__init__.py` and `scripts/3d/*/*_ik.sh`)."""
    site = env.ik_site_id
    if site is None or site < 0:
        raise ValueError(f"task {env.name!r} has no IK site (Env.ik_site_id)")
    return int(site)


# The original scripts' Cartesian action ranges (`--action_range` of clvrai/mopa-rl, `scripts/2d/baseline_ik.sh`,
# `scripts/2d/mopa_ik.sh`, `scripts/3d/*/baseline_ik.sh`, `scripts/3d/*/mopa_ik.sh`): (task, with planner) ->
# metres per unit u.
IK_ACTION_RANGES = {
    ("push2d", False): 0.01, ("sawyer_push", False): 0.001, ("sawyer_lift", False): 0.001,
    ("sawyer_assembly", False): 0.001,
    ("push2d", True): 0.1, ("sawyer_push", True): 0.1, ("sawyer_lift", True): 0.2, ("sawyer_assembly", True): 0.2,
    ("reach2d", False): 0.01, ("reach2d", True): 0.1,  # our task (no original script): 2D Push's
}


def make_ik_space(env: Env, action_range: float, rot_weight: float) -> IKSpace:
    """The task's end-effector action space: the IK site's position in the task's box `Env.IK_BOX` (2D: x, y in
    [-0.41, 0.41]^2; Sawyer: xyz in the world box) plus `Env.IK_ROT_DIMS` rotation entries (Sawyer: 3)."""
    if env.IK_BOX is None:
        raise ValueError(f"task {env.name!r} has no end-effector action space (Env.IK_BOX)")
    # The original's 0.01 tolerance exceeds the SAC IK steps (0.001-0.01 m): from the current joints the IK
    # would stop at once and the arm never move. A tenth of the step keeps the target meaningful.
    config = IKConfig(rot_weight=rot_weight, tolerance=min(0.01, 0.1 * action_range))
    lo, hi = env.IK_BOX
    return IKSpace(len(lo), env.IK_ROT_DIMS, env.gripper_dim, action_range, tuple(lo), tuple(hi), config)


def site_pose(env: Env, data: mjx.Data, site: int) -> tuple[jax.Array, jax.Array]:
    """World position (3,) and (w, x, y, z) orientation (4,) of `site` in forward-computed `data`."""
    body = int(env.mj_model.site_bodyid[site])
    quat = mjx_math.quat_mul(data.xquat[body], jnp.asarray(env.mj_model.site_quat[site], jnp.float32))
    return data.site_xpos[site], quat


def _rotation_vector(quat: jax.Array) -> jax.Array:
    """Axis * angle (3,) of a unit quaternion, angle in (-pi, pi]."""
    quat = jnp.where(quat[0] < 0, -quat, quat)
    sin_half = jnp.linalg.norm(quat[1:])
    angle = 2.0 * jnp.arctan2(sin_half, quat[0])
    return quat[1:] * jnp.where(sin_half > 1e-9, angle / jnp.maximum(sin_half, 1e-9), 2.0)


def _rotation_quat(rotvec: jax.Array) -> jax.Array:
    """Unit quaternion (4,) of a rotation vector (3,)."""
    angle = jnp.linalg.norm(rotvec)
    axis = rotvec / jnp.maximum(angle, 1e-9)
    return jnp.concatenate([jnp.cos(0.5 * angle)[None], jnp.sin(0.5 * angle) * axis])


def _kinematics_at(env: Env, data: mjx.Data, q: jax.Array) -> mjx.Data:
    """`data` with the robot joints set to `q` (dof,) and its kinematics (and com positions) recomputed."""
    d = mjx.kinematics(env.mjx_model, data.replace(qpos=data.qpos.at[jnp.asarray(env.robot_qpos_ids)].set(q)))
    return mjx.com_pos(env.mjx_model, d)


def site_pose_at(env: Env, data: mjx.Data, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World position (3,) and orientation (4,) of the IK site with the robot at joints `q` (single env)."""
    return site_pose(env, _kinematics_at(env, data, q), ik_site(env))


def solve_ik(env: Env, data: mjx.Data, target_pos: jax.Array, target_quat: jax.Array | None,
             config: "IKConfig | IKNumbers", pos_dims: int = 3) -> IKResult:
    """Robot joints that put the IK site at `target_pos` (pos_dims,) (and `target_quat` (4,) wxyz), from `data`'s
    joints.

    Single env (vmap it); non-robot joints of `data` stay fixed. `config`: the solver settings, as Python
    numbers (`IKConfig`) or device data (`IKNumbers`).
    """
    m, site = env.mjx_model, ik_site(env)
    body = int(env.mj_model.site_bodyid[site])
    qpos_ids, dof_ids = jnp.asarray(env.robot_qpos_ids), np.asarray(env.robot_qvel_ids)
    lo, hi = jnp.asarray(env.joint_limits[:, 0]), jnp.asarray(env.joint_limits[:, 1])

    def error_and_jacobian(q):
        d = _kinematics_at(env, data, q)
        pos, quat = site_pose(env, d, site)
        jac_pos, jac_rot = mjx.jac(m, d, pos, body)
        err = target_pos - pos[:pos_dims]
        jac = jac_pos[dof_ids, :pos_dims].T
        norm = jnp.linalg.norm(err)
        if target_quat is not None:
            err_rot = _rotation_vector(mjx_math.quat_mul(target_quat, mjx_math.quat_inv(quat)))
            err = jnp.concatenate([err, err_rot])
            jac = jnp.concatenate([jac, jac_rot[dof_ids].T], axis=0)
            norm = norm + config.rot_weight * jnp.linalg.norm(err_rot)
        return err, jac, norm

    def cond(carry):
        i, _, _, _, norm = carry
        return (i < config.max_iterations) & (norm >= config.tolerance)

    def body_fn(carry):
        i, q, err, jac, norm = carry
        lam = jnp.where(norm > config.damping_threshold, config.damping, config.min_damping)
        dq = jac.T @ jnp.linalg.solve(jac @ jac.T + lam * jnp.eye(jac.shape[0]), err)
        dq = dq * jnp.minimum(1.0, config.max_update_norm / jnp.maximum(jnp.linalg.norm(dq), 1e-12))
        q = jnp.clip(q + dq, lo, hi)
        return (i + 1, q, *error_and_jacobian(q))

    q0 = jnp.clip(data.qpos[qpos_ids], lo, hi)
    iterations, q, _, _, norm = jax.lax.while_loop(cond, body_fn, (jnp.int32(0), q0, *error_and_jacobian(q0)))
    return IKResult(q=q, error=norm, iterations=iterations)


@struct.dataclass
class IKNumbers:
    """The numeric settings of an `IKSpace` (and its `IKConfig`) as device data (float32 / int32 scalars and
    the box), so that one traced IK serves every setting of one action layout (`batch_joint_targets`)."""

    action_range: jax.Array
    box_lo: jax.Array
    box_hi: jax.Array
    max_iterations: jax.Array
    tolerance: jax.Array
    damping: jax.Array
    damping_threshold: jax.Array
    min_damping: jax.Array
    max_update_norm: jax.Array
    rot_weight: jax.Array

    @classmethod
    def of(cls, space: IKSpace) -> "IKNumbers":
        c, f = space.config, np.float32
        return cls(action_range=f(space.action_range), box_lo=np.asarray(space.box_lo, f),
                   box_hi=np.asarray(space.box_hi, f), max_iterations=np.int32(c.max_iterations),
                   tolerance=f(c.tolerance), damping=f(c.damping), damping_threshold=f(c.damping_threshold),
                   min_damping=f(c.min_damping), max_update_norm=f(c.max_update_norm), rot_weight=f(c.rot_weight))


def _joint_target(env: Env, pos_dims: int, rot_dims: int, data: mjx.Data, u: jax.Array, n: IKNumbers) -> IKResult:
    """Joint target of the end-effector action `u` (pos_dims + rot_dims + gripper,) from the forward-computed
    `data` (single env).

    Target position: the site's current position plus `action_range * u[:pos_dims]`, clipped to the box;
    target orientation: the rotation vector `action_range * u[pos_dims:pos_dims + 3]` applied (in the world
    frame) to the site's current orientation.
    """
    site = ik_site(env)
    pos, quat = site_pose(env, data, site)
    p = pos_dims
    target_pos = jnp.clip(pos[:p] + n.action_range * u[:p], n.box_lo, n.box_hi)
    target_quat = None
    if rot_dims:
        target_quat = mjx_math.quat_mul(_rotation_quat(n.action_range * u[p:p + 3]), quat)
    return solve_ik(env, data, target_pos, target_quat, n, pos_dims=p)


def batch_joint_targets(env: Env, space: IKSpace, data: mjx.Data, u: jax.Array) -> jax.Array:
    """(N, dof) IK joint targets of end-effector actions `u` (N, action_dim) from a batch of forward-computed
    `data` (`_joint_target` per env).

    One jitted function per task physics and action layout, with the numeric settings as data: the
    systems on a task (SAC IK, MoPA-SAC IK, their three sampling modes) trace the MJX IK loop once.
    """
    return _batched_joint_targets(env.physics_env, space.pos_dims, space.rot_dims)(data, u, IKNumbers.of(space))


@functools.lru_cache(maxsize=32)
def _batched_joint_targets(env: Env, pos_dims: int, rot_dims: int):
    def q_of(data, u, numbers):
        return _joint_target(env, pos_dims, rot_dims, data, u, numbers).q

    return jax.jit(jax.vmap(q_of, in_axes=(0, 0, None)))


def ik_segment_action(env: Env, space: IKSpace, data: mjx.Data, dq_step: float, gripper: jax.Array | None = None):
    """A `replay.SegmentAction` for reused path segments in the end-effector action space (MoPA-SAC IK).

    The action of the segment from waypoint n to k is the IK site's displacement between the two
    waypoints' forward kinematics, in units of `action_range` (position, and the world-frame rotation
    vector of q_k q_n^-1), with gripper entries `gripper` (gripper_dim,), the raw command executed along
    the path (default 0); it would call the planner iff some joint moves more than `dq_step` (MoPA-SAC
    IK's routing). `data` is the env's (single, forward-computed) state, whose non-robot joints are
    irrelevant to the site pose.
    """
    p = space.pos_dims

    def action_of(waypoints: jax.Array, start: jax.Array, goal: jax.Array) -> tuple[jax.Array, jax.Array]:
        pos, quat = jax.vmap(lambda q: site_pose_at(env, data, q))(jnp.concatenate([waypoints[start], waypoints[goal]]))
        m = start.shape[0]
        parts = [(pos[m:, :p] - pos[:m, :p]) / space.action_range]
        if space.rot_dims:
            rel = jax.vmap(lambda a, b: mjx_math.quat_mul(b, mjx_math.quat_inv(a)))(quat[:m], quat[m:])
            parts.append(jax.vmap(_rotation_vector)(rel) / space.action_range)
        grip = jnp.zeros((space.gripper_dim,), pos.dtype) if gripper is None else jnp.asarray(gripper, pos.dtype)
        parts.append(jnp.broadcast_to(grip, (m, space.gripper_dim)))
        calls_planner = jnp.max(jnp.abs(waypoints[goal] - waypoints[start]), axis=-1) > dq_step
        return jnp.concatenate(parts, axis=-1), calls_planner

    return action_of

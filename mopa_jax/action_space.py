"""MoPA action space: piecewise rescaling f(u), its inverse, and direct-vs-planner routing.

Implements the action-space rescaling of paper Sec. 3.3, Eq. (1): the policy
output ``u in [-1, 1]^d`` maps per joint to a displacement

    f(u) = (dq_step / omega) * u                                           if |u| < omega
    f(u) = sign(u) * [dq_step + (dq_mp - dq_step) * (|u| - omega) / (1 - omega)]  otherwise

so ``|u| <= omega`` covers the direct-execution box ``[-dq_step, dq_step]`` and the rest covers the
motion-planner region up to ``dq_mp``. The boundary ``|u| == omega`` uses the second branch, which
gives exactly ``dq_step`` (both branches agree there; the paper writes ``<=`` for the first one).
The planner is called iff ``max_j |u_j| > omega`` over the joint entries (strict), i.e.
``||f(u)||_inf > dq_step``. Gripper entries (Sawyer Lift) are not rescaled and never route.

``omega == 0`` (used by the original discrete scripts) has no direct region:
``f(u) = sign(u) * (dq_step + (dq_mp - dq_step) * |u|)``. The discrete variant's "direct
execution of raw u" is a trainer concern, not part of this map.

All functions are pure, jittable and work on any leading batch shape ``(..., action_dim)``; the
``ActionSpace`` is a hashable static value (close over it or pass it as a static argument).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from mopa_jax.config import check_joint_steps


@dataclass(frozen=True)
class ActionSpace:
    """Static description of the MoPA action space.

    Attributes:
      joint_dim: number of arm joint entries (4 for 2D Push, 7 for Sawyer); they come first.
      gripper_dim: number of trailing gripper entries (0, or 1 for Sawyer Lift).
      dq_step: direct-execution joint step ``Delta q_step`` (rad).
      dq_mp: largest planner displacement ``Delta q_MP`` (rad).
      omega: rescaling threshold in ``[0, 1)``.
    """

    joint_dim: int
    gripper_dim: int
    dq_step: float
    dq_mp: float
    omega: float

    def __post_init__(self):
        if self.joint_dim < 1:
            raise ValueError(f"joint_dim must be >= 1, got {self.joint_dim}")
        if self.gripper_dim not in (0, 1):
            raise ValueError(f"gripper_dim must be 0 or 1, got {self.gripper_dim}")
        check_joint_steps(self.dq_step, self.dq_mp, self.omega)

    @property
    def action_dim(self) -> int:
        """Policy output size: joint entries followed by gripper entries."""
        return self.joint_dim + self.gripper_dim


def _split(x: jax.Array, space: ActionSpace) -> tuple[jax.Array, jax.Array]:
    return x[..., : space.joint_dim], x[..., space.joint_dim :]


def _rescale_joints(u: jax.Array, space: ActionSpace) -> jax.Array:
    """Eq. (1) on joint entries only, ``(..., joint_dim) -> (..., joint_dim)``."""
    abs_u = jnp.abs(u)
    far = jnp.sign(u) * (
        space.dq_step + (space.dq_mp - space.dq_step) * (abs_u - space.omega) / (1.0 - space.omega)
    )
    if space.omega == 0.0:
        return far
    near = (space.dq_step / space.omega) * u
    return jnp.where(abs_u < space.omega, near, far)


def _inverse_joints(a: jax.Array, space: ActionSpace) -> jax.Array:
    """Inverse of Eq. (1) on joint entries only, ``(..., joint_dim) -> (..., joint_dim)``."""
    abs_a = jnp.abs(a)
    far = jnp.sign(a) * (
        space.omega + (abs_a - space.dq_step) * (1.0 - space.omega) / (space.dq_mp - space.dq_step)
    )
    near = (space.omega / space.dq_step) * a
    return jnp.where(abs_a < space.dq_step, near, far)


def rescale_action(u: jax.Array, space: ActionSpace) -> jax.Array:
    """Policy output to joint displacement, Eq. (1); gripper entries pass through.

    Args:
      u: policy output, ``(..., action_dim)``, normally in ``[-1, 1]``.
    Returns:
      ``a``, ``(..., action_dim)``: joint displacements (rad) then the raw gripper entries.
    """
    joints, gripper = _split(u, space)
    return jnp.concatenate([_rescale_joints(joints, space), gripper], axis=-1)


def inverse_rescale_action(a: jax.Array, space: ActionSpace) -> jax.Array:
    """Exact inverse of ``rescale_action`` on joint entries; gripper entries pass through.

    Joint displacements beyond ``dq_mp`` map to ``|u| > 1`` (callers filter on that). With
    ``omega == 0`` the band ``0 < |a| <= dq_step`` is outside the image of f and maps to 0.

    Args:
      a: ``(..., action_dim)`` joint displacements (rad) then gripper entries.
    Returns:
      ``u``, ``(..., action_dim)``.
    """
    joints, gripper = _split(a, space)
    return jnp.concatenate([_inverse_joints(joints, space), gripper], axis=-1)


def needs_planner(u: jax.Array, space: ActionSpace) -> jax.Array:
    """Whether ``u`` routes to the motion planner: ``max_j |u_j| > omega`` over joints (strict).

    Args:
      u: ``(..., action_dim)`` policy output.
    Returns:
      ``(...,)`` bool.
    """
    joints, _ = _split(u, space)
    return jnp.max(jnp.abs(joints), axis=-1) > space.omega


def direct_joint_delta(u: jax.Array, space: ActionSpace) -> jax.Array:
    """Joint displacement for direct execution: ``clip(f(u), -dq_step, dq_step)`` on joints.

    For ``|u| <= omega`` this is ``(dq_step / omega) * u``, matching the Sawyer env's
    ``clip(s * u / omega, -s, s)`` (clvrai/mopa-rl: `rl/mopa_rollouts.py` divides u by omega, the task env's `_step`,
    e.g. `env/sawyer/sawyer_push_obstacle.py`, scales by `_ac_scale` = s and clips); the clip only matters for
    inputs that would have routed to the planner.

    Args:
      u: ``(..., action_dim)`` policy output.
    Returns:
      ``(..., joint_dim)`` joint displacement (rad).
    """
    joints, _ = _split(u, space)
    return jnp.clip(_rescale_joints(joints, space), -space.dq_step, space.dq_step)


def gripper_command(u: jax.Array, space: ActionSpace) -> jax.Array:
    """The raw gripper entries of ``u``, ``(..., gripper_dim)`` (empty when gripper_dim == 0)."""
    return _split(u, space)[1]

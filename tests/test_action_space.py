"""Tests for the MoPA rescaling f(u) (paper Eq. 1), its inverse and the routing rule."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mopa_jax.action_space import (
    ActionSpace,
    direct_joint_delta,
    gripper_command,
    inverse_rescale_action,
    needs_planner,
    rescale_action,
)

OMEGAS = (0.0, 0.1, 0.5, 0.7, 0.9)
SAWYER_LIFT = dict(joint_dim=7, gripper_dim=1, dq_step=0.05, dq_mp=0.5)
PUSH_2D = dict(joint_dim=4, gripper_dim=0, dq_step=0.1, dq_mp=1.0)


@functools.lru_cache(maxsize=None)
def _jitted(space: ActionSpace):
    forward = jax.jit(lambda u: rescale_action(u, space))
    return forward, jax.jit(lambda a: inverse_rescale_action(a, space))


unit_batches = hnp.arrays(
    np.float32, (16, 8), elements=st.floats(-1.0, 1.0, width=32, allow_subnormal=False)
)
presets = st.sampled_from([SAWYER_LIFT, PUSH_2D])


@settings(max_examples=40, deadline=None)
@given(u=unit_batches, omega=st.sampled_from(OMEGAS), preset=presets)
def test_inverse_of_rescale_is_identity(u, omega, preset):
    space = ActionSpace(omega=omega, **preset)
    u = u[:, : space.action_dim]
    f, f_inv = _jitted(space)
    np.testing.assert_allclose(f_inv(f(u)), u, atol=1e-6, rtol=0)


@settings(max_examples=40, deadline=None)
@given(unit=unit_batches, omega=st.sampled_from(OMEGAS), preset=presets)
def test_rescale_of_inverse_is_identity(unit, omega, preset):
    space = ActionSpace(omega=omega, **preset)
    a = unit[:, : space.action_dim] * np.float32(space.dq_mp)
    if omega == 0.0:
        # The band 0 < |a| <= dq_step is not in the image of f when omega == 0.
        joints = a[:, : space.joint_dim]
        in_gap = np.abs(joints) <= np.float32(space.dq_step)
        a[:, : space.joint_dim] = np.where(in_gap, 0.0, joints)
    f, f_inv = _jitted(space)
    np.testing.assert_allclose(f(f_inv(a)), a, atol=1e-6, rtol=0)


def test_rescale_hand_values():
    space = ActionSpace(omega=0.5, **SAWYER_LIFT)
    u = jnp.array([0.25, -0.5, 0.5, 0.75, -1.0, 1.0, 0.0, 0.3])
    a = rescale_action(u, space)
    expected = [0.025, -0.05, 0.05, 0.05 + 0.45 * 0.5, -0.5, 0.5, 0.0, 0.3]
    np.testing.assert_allclose(a, expected, atol=1e-7)


def test_routing_threshold_and_boundary():
    space = ActionSpace(omega=0.7, **SAWYER_LIFT)
    omega = np.float32(0.7)
    at_boundary = jnp.zeros(8).at[3].set(-omega)
    assert not bool(needs_planner(at_boundary, space))
    # Exactly at omega, f gives exactly dq_step: the boundary is direct.
    assert float(rescale_action(at_boundary, space)[3]) == -np.float32(0.05)
    above = at_boundary.at[3].set(-np.nextafter(omega, np.float32(1.0)))
    assert bool(needs_planner(above, space))
    # The gripper entry never routes to the planner.
    assert not bool(needs_planner(jnp.zeros(8).at[7].set(1.0), space))


def test_routing_matches_displacement_rule_away_from_boundary():
    space = ActionSpace(omega=0.5, **PUSH_2D)
    u = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (512, 4)), jnp.float32)
    u = jnp.where(jnp.abs(jnp.abs(u) - 0.5) < 1e-4, 0.0, u)
    by_displacement = jnp.max(jnp.abs(rescale_action(u, space)), axis=-1) > space.dq_step
    np.testing.assert_array_equal(needs_planner(u, space), by_displacement)


def test_gripper_passthrough_and_direct_delta():
    space = ActionSpace(omega=0.5, **SAWYER_LIFT)
    u = jnp.array([[0.1, -0.2, 0.3, -0.4, 0.5, 0.0, -0.05, -0.9]])
    assert float(rescale_action(u, space)[0, 7]) == pytest.approx(-0.9)
    assert float(inverse_rescale_action(u, space)[0, 7]) == pytest.approx(-0.9)
    np.testing.assert_allclose(gripper_command(u, space), [[-0.9]])
    delta = direct_joint_delta(u, space)
    assert delta.shape == (1, 7)
    np.testing.assert_allclose(delta, 0.1 * u[:, :7], atol=1e-7)
    # Inputs that would route to the planner are clipped to the direct box.
    big = jnp.array([0.9, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(direct_joint_delta(big, space)[:2], [0.05, -0.05], atol=1e-7)


def test_omega_zero_has_no_direct_region():
    space = ActionSpace(omega=0.0, **PUSH_2D)
    u = jnp.array([0.0, 1e-3, -0.5, 1.0])
    np.testing.assert_allclose(
        rescale_action(u, space), [0.0, 0.1 + 0.9e-3, -(0.1 + 0.45), 1.0], atol=1e-6
    )
    assert bool(jnp.all(jnp.isfinite(inverse_rescale_action(u, space))))
    assert bool(needs_planner(u, space))
    assert not bool(needs_planner(jnp.zeros(4), space))
    np.testing.assert_allclose(direct_joint_delta(u, space), [0.0, 0.1, -0.1, 0.1], atol=1e-7)


def test_any_leading_batch_shape():
    space = ActionSpace(omega=0.5, **SAWYER_LIFT)
    u = jnp.zeros((2, 3, 8)).at[..., 0].set(0.9)
    assert rescale_action(u, space).shape == (2, 3, 8)
    assert needs_planner(u, space).shape == (2, 3)
    assert direct_joint_delta(u, space).shape == (2, 3, 7)


@pytest.mark.parametrize(
    "overrides, field",
    [
        (dict(omega=1.0), "omega"),
        (dict(omega=-0.1), "omega"),
        (dict(dq_mp=0.05), "dq_mp"),
        (dict(dq_step=0.0), "dq_step"),
        (dict(gripper_dim=2), "gripper_dim"),
        (dict(joint_dim=0), "joint_dim"),
    ],
)
def test_validation_names_the_field(overrides, field):
    kwargs = dict(SAWYER_LIFT, omega=0.5) | overrides
    with pytest.raises(ValueError, match=field):
        ActionSpace(**kwargs)


def test_action_dim():
    assert ActionSpace(omega=0.5, **SAWYER_LIFT).action_dim == 8
    assert ActionSpace(omega=0.7, **PUSH_2D).action_dim == 4

"""Tests for the device replay ring buffer and motion-plan segment reuse."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import replay
from mopa_jax.action_space import ActionSpace

GAMMA = 0.99
_insert = jax.jit(replay.insert)
_sample = jax.jit(replay.sample, static_argnums=2)


def _rows(buffer: replay.ReplayBuffer, ids) -> replay.Transition:
    """A batch whose every field encodes the row id, so stored rows are identifiable."""
    ids = jnp.asarray(ids, jnp.float32)
    example = buffer.example_transition()
    return jax.tree.map(
        lambda x: jnp.broadcast_to(ids.reshape((-1,) + (1,) * x.ndim), ids.shape + x.shape), example
    )


def test_init_shapes():
    buffer = replay.ReplayBuffer(capacity=7, obs_size=3, action_size=2)
    state = replay.init(buffer)
    assert state.capacity == 7
    assert state.data.obs.shape == (7, 3) and state.data.action.shape == (7, 2)
    assert state.data.steps.shape == (7,)
    assert int(state.size) == 0 and int(state.insert_pos) == 0


def test_wrap_around():
    buffer = replay.ReplayBuffer(capacity=5, obs_size=3, action_size=2)
    state = _insert(replay.init(buffer), _rows(buffer, [0, 1, 2]))
    state = _insert(state, _rows(buffer, [3, 4, 5, 6]))
    assert int(state.size) == 5 and int(state.insert_pos) == 2
    np.testing.assert_array_equal(state.data.reward, [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(state.data.obs[:, 0], [5, 6, 2, 3, 4])


def test_masked_insert_under_jit():
    buffer = replay.ReplayBuffer(capacity=5, obs_size=3, action_size=2)
    mask = jnp.array([True, False, True, False])
    state = _insert(replay.init(buffer), _rows(buffer, [1, 2, 3, 4]), mask)
    assert int(state.size) == 2 and int(state.insert_pos) == 2
    np.testing.assert_array_equal(state.data.reward, [1, 3, 0, 0, 0])
    # All-masked insert changes nothing.
    same = _insert(state, _rows(buffer, [7, 8, 9, 10]), jnp.zeros(4, bool))
    np.testing.assert_array_equal(same.data.reward, state.data.reward)
    assert int(same.size) == 2 and int(same.insert_pos) == 2
    # Masked rows wrap correctly too: 4 valid of 4 from position 2 -> rows 2, 3, 4, 0.
    state = _insert(state, _rows(buffer, [5, 6, 7, 8]), jnp.ones(4, bool))
    np.testing.assert_array_equal(state.data.reward, [8, 3, 5, 6, 7])
    assert int(state.size) == 5 and int(state.insert_pos) == 1


def test_insert_larger_than_capacity_raises():
    buffer = replay.ReplayBuffer(capacity=2, obs_size=1, action_size=1)
    with pytest.raises(ValueError, match="capacity"):
        _insert(replay.init(buffer), _rows(buffer, [1, 2, 3]))


def test_sample_only_stored_rows():
    buffer = replay.ReplayBuffer(capacity=10, obs_size=2, action_size=1)
    state = _insert(replay.init(buffer), _rows(buffer, [1, 2, 3]))
    batch = _sample(state, jax.random.key(0), 600)
    assert batch.obs.shape == (600, 2)
    assert set(np.asarray(batch.reward).tolist()) == {1.0, 2.0, 3.0}
    # Full buffer: every row is reachable.
    state = _insert(state, _rows(buffer, np.arange(4, 11)))
    batch = _sample(state, jax.random.key(1), 2000)
    assert set(np.asarray(batch.reward).tolist()) == set(range(1, 11))


# Reuse of a made-up 6-step plan (Hmax = 8; the last two slots are padding that must be unused).
REUSE_SPACE = ActionSpace(joint_dim=2, gripper_dim=1, dq_step=0.05, dq_mp=0.5, omega=0.5)
N_EXEC = 6
H_MAX = 8
GRIPPER = 0.7  # the raw gripper command the collector executed on every waypoint of the plan
STEP_SIZES = np.array([0.03, 0.09, 0.09, 0.09, 0.09, 0.12])


def _made_up_plan():
    joint0 = np.concatenate([[0.0], np.cumsum(STEP_SIZES), [50.0, 60.0]])
    joint1 = -0.01 * np.arange(H_MAX + 1)
    waypoints = np.stack([joint0, joint1], axis=-1)  # (9, 2)
    obs = np.repeat(np.arange(H_MAX + 1, dtype=np.float64)[:, None], 3, axis=1)  # obs[k] = k
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 1e3, 1e3])  # r_i = i + 1
    dones = np.array([0, 0, 0, 0, 0, 1, 1, 1], np.float64)
    return obs, rewards, dones, waypoints


def _inverse_f(d, space):
    """Hand-written inverse of Eq. (1), float64."""
    s, mp, w = space.dq_step, space.dq_mp, space.omega
    far = np.sign(d) * (w + (np.abs(d) - s) * (1 - w) / (mp - s))
    return np.where(np.abs(d) < s, d * w / s, far)


@functools.lru_cache(maxsize=None)
def _reuse_fn(m: int, include_pre_plan_start: bool):
    def run(keys, n_exec):
        obs, rewards, dones, waypoints = (jnp.asarray(x, jnp.float32) for x in _made_up_plan())
        return jax.vmap(
            lambda key: replay.reuse_segments(
                obs, rewards, dones, waypoints, n_exec, key, m, REUSE_SPACE, GAMMA,
                include_pre_plan_start=include_pre_plan_start, gripper=jnp.array([GRIPPER]),
            )
        )(keys)

    return jax.jit(run)


def test_reuse_segments_match_hand_computation():
    m = 10
    keys = jax.random.split(jax.random.key(0), 64)
    batch, mask = jax.tree.map(np.asarray, _reuse_fn(m, True)(keys, N_EXEC))
    assert batch.obs.shape == (64, m, 3) and mask.shape == (64, m)
    _, _, dones, waypoints = _made_up_plan()
    assert not mask[:, N_EXEC:].any(), "at most min(n_exec, m) draws"
    seen = set()
    for key_i, draw in zip(*np.nonzero(mask)):
        n, k = int(batch.obs[key_i, draw, 0]), int(batch.next_obs[key_i, draw, 0])
        assert 0 <= n < k <= N_EXEC
        seen.add((n, k))
        expected_reward = sum(GAMMA ** (i - n) * (i + 1) for i in range(n, k))
        np.testing.assert_allclose(batch.reward[key_i, draw], expected_reward, rtol=1e-6)
        assert batch.steps[key_i, draw] == k - n
        assert batch.done[key_i, draw] == dones[k - 1]
        u = _inverse_f(waypoints[k] - waypoints[n], REUSE_SPACE)
        # The gripper entry is the command that was executed along the segment, not 0.
        np.testing.assert_allclose(batch.action[key_i, draw], [u[0], u[1], GRIPPER], atol=1e-6)
        assert np.abs(u).max() > REUSE_SPACE.omega and np.abs(u).max() <= 1.0
    # Duplicated pairs within one call are dropped.
    for key_i in range(64):
        pairs = list(zip(batch.obs[key_i, mask[key_i], 0], batch.next_obs[key_i, mask[key_i], 0]))
        assert len(pairs) == len(set(pairs))
    # (0, 1) is a direct-sized move and (0, 6) moves 0.51 > dq_mp: never kept.
    assert (0, 1) not in seen and (0, 6) not in seen
    assert (0, 2) in seen, "the pre-plan state is a valid start by default"
    # One segment spelled out: (1, 4) moves joint0 by 0.27 and joint1 by -0.03.
    assert (1, 4) in seen
    key_i, draw = next(
        (i, j)
        for i, j in zip(*np.nonzero(mask))
        if (batch.obs[i, j, 0], batch.next_obs[i, j, 0]) == (1, 4)
    )
    np.testing.assert_allclose(batch.reward[key_i, draw], 2 + 0.99 * 3 + 0.99**2 * 4, rtol=1e-6)
    np.testing.assert_allclose(
        batch.action[key_i, draw], [0.5 + 0.22 * 0.5 / 0.45, -0.3, GRIPPER], atol=1e-6
    )
    assert batch.steps[key_i, draw] == 3 and batch.done[key_i, draw] == 0


def test_reuse_segments_original_start_and_short_plans():
    keys = jax.random.split(jax.random.key(1), 64)
    batch, mask = _reuse_fn(10, False)(keys, N_EXEC)
    assert mask.any()
    starts = np.asarray(batch.obs[..., 0])[np.asarray(mask)]
    assert np.all(starts >= 1), "the original never starts at s_t"
    # Plans of <= 3 executed steps give no reused transitions.
    _, short_mask = _reuse_fn(10, True)(keys, 3)
    assert not np.asarray(short_mask).any()

"""TD3 on a fixed batch: target policy smoothing, the SMDP target, delayed actor and target updates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import replay
from mopa_jax.agents import sac, td3

OBS_SIZE, ACTION_SIZE, BATCH = 5, 3, 32
CONFIG = td3.TD3Config(hidden=(32, 32), batch_size=BATCH, actor_lr=1e-3, critic_lr=1e-3, reward_scale=0.5)
_init_state = jax.jit(td3.init_td3_state, static_argnums=(1, 2, 3))
_update = jax.jit(td3.td3_update, static_argnums=(3,))


def _same(a, b) -> bool:
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_config_defaults_validation_and_from_sac():
    c = td3.TD3Config()
    assert (c.target_noise, c.noise_clip, c.action_noise, c.policy_delay) == (0.2, 0.5, 0.1, 2)
    shared = td3.TD3Config.from_sac(sac.SACConfig(gamma=0.9, hidden=(8,), reward_scale=0.2), policy_delay=3)
    assert (shared.gamma, shared.hidden, shared.reward_scale, shared.policy_delay) == (0.9, (8,), 0.2, 3)
    with pytest.raises(ValueError, match="policy_delay"):
        td3.TD3Config(policy_delay=0)
    with pytest.raises(ValueError, match="noise_clip"):
        td3.TD3Config(noise_clip=-1.0)


def test_target_policy_smoothing_is_clipped_noise_around_the_target_actor():
    state = _init_state(jax.random.PRNGKey(0), CONFIG, OBS_SIZE, ACTION_SIZE)
    networks = td3.make_networks(CONFIG, OBS_SIZE, ACTION_SIZE)
    obs = jax.random.normal(jax.random.PRNGKey(1), (4000, OBS_SIZE))
    mu = networks.deterministic_action(state.target_policy_params, obs)
    a = td3.smoothed_target_action(networks, state.target_policy_params, obs, jax.random.PRNGKey(2), 0.2, 0.5)
    noise = np.asarray(a - mu)
    assert np.abs(noise).max() <= 0.5 + 1e-6
    assert np.abs(a).max() <= 1.0
    assert noise.std() == pytest.approx(0.2, rel=0.05)  # clipping at 2.5 sigma barely changes the std
    tight = td3.smoothed_target_action(networks, state.target_policy_params, obs, jax.random.PRNGKey(2), 0.2, 0.05)
    assert np.abs(np.asarray(tight - mu)).max() <= 0.05 + 1e-6
    np.testing.assert_allclose(np.abs(np.asarray(tight - mu)).max(), 0.05, atol=1e-6)  # clip is active
    exact = td3.smoothed_target_action(networks, state.target_policy_params, obs, jax.random.PRNGKey(2), 0.0, 0.5)
    np.testing.assert_array_equal(exact, mu)


def test_exploration_noise_is_gaussian_around_the_actor():
    state = _init_state(jax.random.PRNGKey(0), CONFIG, OBS_SIZE, ACTION_SIZE)
    networks = td3.make_networks(CONFIG, OBS_SIZE, ACTION_SIZE)
    obs = jax.random.normal(jax.random.PRNGKey(1), (4000, OBS_SIZE))
    u, log_prob = networks.sample_action(state.policy_params, obs, jax.random.PRNGKey(3))
    mu = networks.deterministic_action(state.policy_params, obs)
    assert np.asarray(u - mu).std() == pytest.approx(0.1, rel=0.05)
    assert np.abs(u).max() <= 1.0 and log_prob.shape == (4000,)


def test_critic_target_is_the_smdp_target_of_the_smoothed_action(fixed_batch):
    state = _init_state(jax.random.PRNGKey(0), CONFIG, OBS_SIZE, ACTION_SIZE)
    networks = td3.make_networks(CONFIG, OBS_SIZE, ACTION_SIZE)
    batch = fixed_batch(jax.random.PRNGKey(4))
    key = jax.random.PRNGKey(5)
    _, (_, target_mean) = td3.critic_loss(state.q_params, state.target_q_params, state.target_policy_params,
                                          batch, key, networks, CONFIG)
    a = td3.smoothed_target_action(networks, state.target_policy_params, batch.next_obs, key, 0.2, 0.5)
    q_next = np.min(np.asarray(networks.q_apply(state.target_q_params, batch.next_obs, a)), axis=-1)
    y = 0.5 * np.asarray(batch.reward) + 0.99 ** np.asarray(batch.steps) * (1 - np.asarray(batch.done)) * q_next
    np.testing.assert_allclose(float(target_mean), y.mean(), rtol=1e-5)


@pytest.mark.parametrize("delay", [2, 3])
def test_actor_and_targets_move_only_on_delayed_updates(delay, fixed_batch):
    config = td3.TD3Config(hidden=(32, 32), batch_size=BATCH, policy_delay=delay)
    state = _init_state(jax.random.PRNGKey(0), config, OBS_SIZE, ACTION_SIZE)
    batch = fixed_batch(jax.random.PRNGKey(6))
    for i in range(1, 2 * delay + 1):
        new, metrics = _update(state, batch, jax.random.PRNGKey(10 + i), config)
        assert int(new.step) == i
        assert not _same(new.q_params, state.q_params), "the critics step every update"
        delayed = i % delay == 0
        assert float(metrics.actor_updated) == float(delayed)
        assert _same(new.policy_params, state.policy_params) is not delayed
        assert _same(new.target_policy_params, state.target_policy_params) is not delayed
        assert _same(new.target_q_params, state.target_q_params) is not delayed
        if delayed:  # Polyak: target' = tau * online' + (1 - tau) * target
            for t_new, t_old, online in zip(jax.tree.leaves(new.target_q_params),
                                            jax.tree.leaves(state.target_q_params), jax.tree.leaves(new.q_params)):
                np.testing.assert_allclose(t_new, 0.005 * online + 0.995 * t_old, rtol=1e-5, atol=1e-7)
        assert bool(metrics.finite)
        state = new


def test_update_many_learns_a_fixed_batch(fixed_batch):
    state = _init_state(jax.random.PRNGKey(0), CONFIG, OBS_SIZE, ACTION_SIZE)
    buf = replay.ReplayBuffer(capacity=BATCH, obs_size=OBS_SIZE, action_size=ACTION_SIZE)
    rs = replay.insert(replay.init(buf), fixed_batch(jax.random.PRNGKey(7)))
    many = jax.jit(td3.td3_update_many, static_argnums=(3, 4))
    state1, m1 = many(state, rs, jax.random.PRNGKey(8), CONFIG, 50)
    _, m2 = many(state1, rs, jax.random.PRNGKey(9), CONFIG, 50)
    assert int(state1.step) == 50 and float(m1.actor_updated) == pytest.approx(0.5)
    assert bool(m2.finite) and float(m2.critic_loss) < float(m1.critic_loss)

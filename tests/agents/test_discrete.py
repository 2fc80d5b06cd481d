"""MoPA-SAC Discrete's hybrid policy: straight-through Gumbel-softmax and the SAC update over u ⊕ one_hot(k)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import replay
from mopa_jax.agents import networks as nets
from mopa_jax.agents import sac

OBS_SIZE, CONT, BATCH = 5, 3, 32
CONFIG = sac.SACConfig(hidden=(32, 32), batch_size=BATCH, discrete_actions=2)


def test_gumbel_softmax_samples_one_hot_with_the_softmax_frequencies():
    logits = jnp.broadcast_to(jnp.log(jnp.array([0.2, 0.8])), (20000, 2))
    sample, log_prob = nets.gumbel_softmax_sample(logits, jax.random.PRNGKey(0), 1.0)
    sample = np.asarray(sample)
    np.testing.assert_allclose(sample.sum(axis=1), 1.0, atol=1e-6)
    assert set(np.unique(sample)) <= {0.0, 1.0}
    assert sample[:, 1].mean() == pytest.approx(0.8, abs=0.01)
    np.testing.assert_allclose(log_prob, np.where(sample[:, 1] > 0.5, np.log(0.8), np.log(0.2)), rtol=1e-5)


def test_gumbel_softmax_passes_gradients_to_the_logits():
    def chosen_value(logits):
        sample, _ = nets.gumbel_softmax_sample(logits, jax.random.PRNGKey(1), 1.0)
        return jnp.sum(sample * jnp.array([0.0, 1.0]))

    grad = jax.grad(chosen_value)(jnp.array([0.3, -0.2]))
    assert np.all(np.isfinite(grad)) and float(grad[1]) > 0 > float(grad[0])


def test_hybrid_networks_act_in_u_plus_one_hot():
    networks = sac.make_networks(CONFIG, OBS_SIZE, CONT + 2)
    assert isinstance(networks, nets.HybridSACNetworks)
    params = networks.init_policy(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, OBS_SIZE))
    a, log_prob = networks.sample_action(params, obs, jax.random.PRNGKey(2))
    assert a.shape == (64, CONT + 2) and log_prob.shape == (64,)
    assert np.abs(np.asarray(a[:, :CONT])).max() < 1.0
    np.testing.assert_allclose(a[:, CONT:].sum(axis=1), 1.0, atol=1e-6)
    # Near-uniform initial logits: both choices appear.
    assert 0 < float(a[:, -1].sum()) < 64
    det = networks.deterministic_action(params, obs)
    assert det.shape == (64, CONT + 2) and set(np.unique(np.asarray(det[:, CONT:]))) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="discrete_size"):
        nets.make_sac_networks(OBS_SIZE, 2, discrete_size=2)


def test_sac_update_on_hybrid_actions_targets_minus_d_plus_two_entropy():
    assert CONFIG.resolved_target_entropy(CONT + 2) == -(CONT + 2)
    state = jax.jit(sac.init_sac_state, static_argnums=(1, 2, 3))(jax.random.PRNGKey(0), CONFIG, OBS_SIZE, CONT + 2)
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    choice = jax.nn.one_hot(jax.random.randint(k[1], (BATCH,), 0, 2), 2)
    batch = replay.Transition(obs=jax.random.normal(k[0], (BATCH, OBS_SIZE)),
                              action=jnp.concatenate([jax.random.uniform(k[2], (BATCH, CONT), minval=-1), choice], 1),
                              reward=jax.random.normal(k[3], (BATCH,)),
                              next_obs=jax.random.normal(k[0], (BATCH, OBS_SIZE)),
                              done=jnp.zeros((BATCH,)), steps=jnp.ones((BATCH,)))
    update = jax.jit(sac.sac_update, static_argnums=(3,))
    new, metrics = update(state, batch, jax.random.PRNGKey(4), CONFIG)
    assert bool(metrics.finite)
    logits_kernel = new.policy_params["params"]["logits"]["kernel"]
    assert not np.array_equal(logits_kernel, state.policy_params["params"]["logits"]["kernel"]), \
        "the discrete head must get gradients"

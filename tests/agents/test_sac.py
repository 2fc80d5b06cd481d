"""Tests for the SAC pieces: SMDP target, losses, tanh-Gaussian log-prob, jitted update block."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mopa_jax import replay
from mopa_jax.agents import networks as nets
from mopa_jax.agents import sac

OBS_SIZE, ACTION_SIZE, BATCH = 5, 3, 32
CONFIG = sac.SACConfig(hidden=(32, 32), batch_size=BATCH, actor_lr=1e-3, critic_lr=1e-3)
UPDATES_PER_CALL = 20
# Eager flax init dispatches hundreds of tiny ops; one compile is cheaper on CPU.
_init_state = jax.jit(sac.init_sac_state, static_argnums=(1, 2, 3))


def test_smdp_target_hand_values():
    kwargs = dict(next_q_min=5.0, next_log_prob=-1.0, alpha=0.5, gamma=0.99, reward_scale=0.2)
    # 0.2 * 2 + 0.99 * (5 + 0.5 * 1)
    assert float(sac.smdp_target(2.0, 0.0, 1, **kwargs)) == pytest.approx(5.845, rel=1e-6)
    # 0.2 * 2 + 0.99**7 * 5.5
    assert float(sac.smdp_target(2.0, 0.0, 7.0, **kwargs)) == pytest.approx(
        0.4 + 0.9320653479069899 * 5.5, rel=1e-6
    )
    # A terminal stops bootstrapping whatever H is.
    assert float(sac.smdp_target(2.0, 1.0, 7, **kwargs)) == pytest.approx(0.4, rel=1e-6)
    np.testing.assert_allclose(
        sac.smdp_discount(0.99, jnp.array([1, 7, 0])), [0.99, 0.99**7, 1.0], rtol=1e-6
    )


def test_config_validation_and_target_entropy():
    with pytest.raises(ValueError, match="gamma"):
        sac.SACConfig(gamma=1.5)
    with pytest.raises(ValueError, match="tau"):
        sac.SACConfig(tau=0.0)
    with pytest.raises(ValueError, match="hidden"):
        sac.SACConfig(hidden=())
    assert sac.SACConfig().resolved_target_entropy(7) == -7.0
    assert sac.SACConfig(target_entropy=-2.5).resolved_target_entropy(7) == -2.5
    assert sac.SACConfig(hidden=[8, 8]).hidden == (8, 8)


def test_tanh_gaussian_log_prob_is_a_density():
    mean, log_std = jnp.array([0.3]), jnp.array([math.log(0.8)])
    # Integrate exp(log pi(u)) over u in (-1, 1) on a grid in u (so the tanh log-det matters).
    u = np.linspace(-1 + 1e-6, 1 - 1e-6, 400_001)
    log_density = nets.tanh_gaussian_log_prob(mean, log_std, jnp.arctanh(u)[:, None])
    density = np.exp(np.asarray(log_density))
    assert np.trapezoid(density, u) == pytest.approx(1.0, abs=2e-3)
    # Monte-Carlo: sample frequencies per bin match the density's mass per bin.
    samples, sample_log_prob = nets.tanh_gaussian_sample(
        jnp.broadcast_to(mean, (200_000, 1)),
        jnp.broadcast_to(log_std, (200_000, 1)),
        jax.random.key(0),
    )
    edges = np.linspace(-1, 1, 21)
    freq, _ = np.histogram(np.asarray(samples[:, 0]), bins=edges)
    cdf = np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2 * np.diff(u))])
    mass = np.diff(np.interp(edges, u, cdf))
    np.testing.assert_allclose(freq / 200_000, mass, atol=5e-3)
    # The sampler's log-prob agrees with the closed form in float64.
    x = np.arctanh(np.clip(np.asarray(samples[:1000, 0], np.float64), -1 + 1e-7, 1 - 1e-7))
    gauss = -0.5 * ((x - 0.3) / 0.8) ** 2 - math.log(0.8 * math.sqrt(2 * math.pi))
    closed = gauss - np.log1p(-np.tanh(x) ** 2)
    np.testing.assert_allclose(sample_log_prob[:1000], closed, rtol=1e-3, atol=1e-3)


def test_tanh_log_det_is_stable():
    x = jnp.array([-40.0, -3.0, 0.0, 3.0, 40.0])
    out = nets.tanh_log_det(x)
    assert bool(jnp.all(jnp.isfinite(out)))
    np.testing.assert_allclose(out[1:4], np.log1p(-np.tanh([-3.0, 0.0, 3.0]) ** 2), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out)[[0, 4]], 2 * (math.log(2) - 40.0), rtol=1e-6)


def test_networks_shapes_and_bounds():
    networks = sac.make_networks(CONFIG, OBS_SIZE, ACTION_SIZE)

    state = _init_state(jax.random.key(0), CONFIG, OBS_SIZE, ACTION_SIZE)

    @jax.jit
    def run(policy_params, q_params, key):
        k_obs, k_act = jax.random.split(key)
        obs = jax.random.normal(k_obs, (4, OBS_SIZE))
        u, log_prob = networks.sample_action(policy_params, obs, k_act)
        mode = networks.deterministic_action(policy_params, obs)
        _, log_std = networks.policy_apply(policy_params, obs * 1e6)
        return u, log_prob, mode, networks.q_apply(q_params, obs, u), log_std

    u, log_prob, mode, q, log_std = run(state.policy_params, state.q_params, jax.random.key(1))
    assert u.shape == (4, ACTION_SIZE) and log_prob.shape == (4,)
    assert bool(jnp.all(jnp.abs(u) < 1)) and bool(jnp.all(jnp.abs(mode) < 1))
    assert q.shape == (4, 2)
    assert not np.allclose(q[:, 0], q[:, 1]), "the two critics are independent"
    assert bool(jnp.all((log_std >= nets.LOG_STD_MIN) & (log_std <= nets.LOG_STD_MAX)))


def test_critic_updates_reduce_td_error_on_fixed_batch(fixed_batch):
    state = _init_state(jax.random.key(0), CONFIG, OBS_SIZE, ACTION_SIZE)
    networks = sac.make_networks(CONFIG, OBS_SIZE, ACTION_SIZE)
    batch = fixed_batch(jax.random.key(1))
    optimizer = optax.adam(CONFIG.critic_lr)
    key = jax.random.key(2)  # fixed next-action sample: the TD target stays fixed

    def loss(q_params):
        return sac.critic_loss(
            q_params, state.target_q_params, state.policy_params, jnp.float32(1.0), batch, key,
            networks, CONFIG,
        )[0]

    @jax.jit
    def train(q_params):
        def step(carry, _):
            params, opt_state = carry
            value, grad = jax.value_and_grad(loss)(params)
            updates, opt_state = optimizer.update(grad, opt_state)
            return (optax.apply_updates(params, updates), opt_state), value

        carry = (q_params, optimizer.init(q_params))
        (params, _), values = jax.lax.scan(step, carry, None, length=200)
        return values, loss(params)

    values, final = train(state.q_params)
    assert float(final) < 0.5 * float(values[0])
    assert float(values[-1]) < float(values[len(values) // 2]) < float(values[0])


def test_alpha_moves_toward_target_entropy():
    optimizer = optax.adam(0.1)
    grad_fn = jax.grad(sac.alpha_loss)
    for log_prob, expect_lower in ((jnp.full(8, -1.0), True), (jnp.full(8, 5.0), False)):
        # target_entropy = -3: entropy 1 > -3 => lower alpha; entropy -5 < -3 => raise it.
        log_alpha, opt_state = jnp.float32(0.0), optimizer.init(jnp.float32(0.0))
        for _ in range(5):
            updates, opt_state = optimizer.update(grad_fn(log_alpha, log_prob, -3.0), opt_state)
            log_alpha = optax.apply_updates(log_alpha, updates)
        assert (float(log_alpha) < 0) == expect_lower


@pytest.fixture(scope="module")
def update_block(fixed_batch):
    """A jitted block of SAC updates from a small replay, with a trace counter."""
    traces = []

    def block(state, replay_state, key):
        traces.append(1)
        return sac.sac_update_many(state, replay_state, key, CONFIG, UPDATES_PER_CALL)

    buffer = replay.ReplayBuffer(capacity=64, obs_size=OBS_SIZE, action_size=ACTION_SIZE)
    replay_state = jax.jit(replay.insert)(replay.init(buffer), fixed_batch(jax.random.key(5), 64))
    return jax.jit(block), replay_state, traces


def test_sac_update_many_jits_once_and_learns(update_block):
    block, replay_state, traces = update_block
    state = _init_state(jax.random.key(0), CONFIG, OBS_SIZE, ACTION_SIZE)
    history = []
    for i in range(3):
        state, metrics = block(state, replay_state, jax.random.key(10 + i))
        history.append(metrics)
    assert len(traces) == 1, "no retrace across calls"
    assert int(state.step) == 3 * UPDATES_PER_CALL
    for metrics in history:
        assert bool(metrics.finite)
        for field in ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean"):
            value = getattr(metrics, field)
            assert value.shape == () and np.isfinite(float(value)), field
    assert float(history[-1].critic_loss) < float(history[0].critic_loss)
    # Initial entropy is far above the target -action_size, so alpha decreases.
    assert float(history[-1].alpha) < CONFIG.init_alpha
    # Target critics track the critics slowly (tau = 0.005).
    gaps = jax.tree.map(lambda a, b: jnp.max(jnp.abs(a - b)), state.q_params, state.target_q_params)
    leaves = jax.tree.leaves(gaps)
    assert max(float(x) for x in leaves) > 0


# ---- one update against an independent numpy reference ------------------------------------------------
# A tiny network (one hidden layer of 4) in float64 numpy: forward passes written out, gradients by central
# finite differences. Only the Gaussian noise comes from JAX (the same keys as `sac_update` draws). Adam's
# first step moves every parameter by -lr * g / (|g| + eps), so the update's direction checks each gradient.
REF_OBS, REF_ACT, REF_BATCH = 3, 2, 6
REF_CONFIG = sac.SACConfig(hidden=(4,), batch_size=REF_BATCH, actor_lr=1e-3, critic_lr=2e-3, alpha_lr=0.1,
                           init_alpha=0.5, reward_scale=0.5, gamma=0.9, tau=0.05)


def _np(tree):
    return jax.tree.map(lambda x: np.asarray(x, np.float64), tree)


def _dense(p, x):
    return x @ p["kernel"] + p["bias"]


def _ref_policy(p, obs):
    p = p["params"]
    h = np.maximum(_dense(p["MLPTorso_0"]["Dense_0"], obs), 0.0)
    return _dense(p["mean"], h), np.clip(_dense(p["log_std"], h), nets.LOG_STD_MIN, nets.LOG_STD_MAX)


def _ref_sample(p, obs, eps):
    """(u, log pi(u)) of the tanh-Gaussian for standard-normal noise `eps`."""
    mean, log_std = _ref_policy(p, obs)
    x = mean + np.exp(log_std) * eps
    log_prob = -0.5 * eps ** 2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1.0 - np.tanh(x) ** 2)
    return np.tanh(x), log_prob.sum(-1)


def _ref_q(p, obs, act):
    p, x = p["params"], np.concatenate([obs, act], axis=-1)
    return np.stack([_dense(p[f"q{i}_out"], np.maximum(_dense(p[f"q{i}_torso"]["Dense_0"], x), 0.0))[:, 0]
                     for i in range(2)], axis=-1)


def _fd_grad(loss, params, h=1e-6):
    """Central finite-difference gradient of the float64 `loss(params)` over every leaf entry."""
    leaves, treedef = jax.tree.flatten(params)
    grads = []
    for i, leaf in enumerate(leaves):
        g = np.zeros_like(leaf)
        for j in np.ndindex(leaf.shape):
            def at(delta):
                bumped = [x.copy() for x in leaves]
                bumped[i][j] += delta
                return loss(jax.tree.unflatten(treedef, bumped))
            g[j] = (at(h) - at(-h)) / (2 * h)
        grads.append(g)
    return jax.tree.unflatten(treedef, grads)


def _adam_first_step(params, grads, lr, eps=1e-8):
    return jax.tree.map(lambda p, g: p - lr * g / (np.abs(g) + eps), params, grads)


def test_one_sac_update_matches_a_numpy_reference():
    """The update order (alpha, then actor and critics on the pre-update networks with the new alpha, then
    Polyak), the temperature loss in log alpha, and the semi-MDP target gamma^H with done and reward scale."""
    cfg = REF_CONFIG
    state = sac.init_sac_state(jax.random.key(0), cfg, REF_OBS, REF_ACT)
    # Target critics distinct from the critics, so using the wrong one shows.
    target = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(7), x.shape), state.q_params)
    state = state.replace(target_q_params=target)
    k = jax.random.split(jax.random.key(3), 5)
    batch = replay.Transition(
        obs=jax.random.normal(k[0], (REF_BATCH, REF_OBS)),
        action=jax.random.uniform(k[1], (REF_BATCH, REF_ACT), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (REF_BATCH,)),
        next_obs=jax.random.normal(k[3], (REF_BATCH, REF_OBS)),
        done=jnp.array([0.0, 1.0, 0.0, 0.0, 1.0, 0.0]),
        steps=jnp.array([1.0, 3.0, 7.0, 1.0, 2.0, 12.0]),
    )
    key = jax.random.key(11)
    new, metrics = jax.jit(functools.partial(sac.sac_update, config=cfg))(state, batch, key)

    key_actor, key_critic = jax.random.split(key)
    eps_actor = np.asarray(jax.random.normal(key_actor, (REF_BATCH, REF_ACT)), np.float64)
    eps_next = np.asarray(jax.random.normal(key_critic, (REF_BATCH, REF_ACT)), np.float64)
    pi0, q0, tq0 = _np(state.policy_params), _np(state.q_params), _np(state.target_q_params)
    obs, act, rew, next_obs, done, steps = (np.asarray(x, np.float64) for x in (
        batch.obs, batch.action, batch.reward, batch.next_obs, batch.done, batch.steps))
    log_alpha0, target_entropy = np.log(cfg.init_alpha), -float(REF_ACT)

    # 1. Temperature: loss -log_alpha * mean(log pi + target entropy), one Adam step.
    _, log_pi = _ref_sample(pi0, obs, eps_actor)
    alpha_loss = -log_alpha0 * np.mean(log_pi + target_entropy)
    g_alpha = -np.mean(log_pi + target_entropy)
    log_alpha1 = log_alpha0 - cfg.alpha_lr * g_alpha / (abs(g_alpha) + 1e-8)
    alpha1 = np.exp(log_alpha1)
    np.testing.assert_allclose(float(metrics.alpha_loss), alpha_loss, rtol=1e-5)
    np.testing.assert_allclose(float(new.log_alpha), log_alpha1, rtol=1e-6)
    np.testing.assert_allclose(float(metrics.alpha), alpha1, rtol=1e-6)

    # 2. Actor: mean(alpha_new log pi - min_i Q_i(s, u)), pre-update critics, the same noise as step 1.
    def actor_loss(p):
        u, lp = _ref_sample(p, obs, eps_actor)
        return np.mean(alpha1 * lp - _ref_q(q0, obs, u).min(-1))

    # 3. Critics: y = scale r + gamma^H (1 - done) (min_i Q'_i(s', a') - alpha_new log pi(a'|s')), a' from the
    #    pre-update policy; loss sum_i 0.5 mean((Q_i - y)^2).
    a_next, lp_next = _ref_sample(pi0, next_obs, eps_next)
    y = cfg.reward_scale * rew + cfg.gamma ** steps * (1 - done) * (
        _ref_q(tq0, next_obs, a_next).min(-1) - alpha1 * lp_next)

    def critic_loss(p):
        return np.sum(0.5 * np.mean((_ref_q(p, obs, act) - y[:, None]) ** 2, axis=0))

    np.testing.assert_allclose(float(metrics.actor_loss), actor_loss(pi0), rtol=1e-5)
    np.testing.assert_allclose(float(metrics.critic_loss), critic_loss(q0), rtol=1e-5)
    np.testing.assert_allclose(float(metrics.target_q_mean), y.mean(), rtol=1e-5, atol=1e-6)

    # Parameters: one Adam step along each loss's gradient (checked where the gradient is clearly non-zero).
    for old, grad, lr, got in ((pi0, _fd_grad(actor_loss, pi0), cfg.actor_lr, new.policy_params),
                               (q0, _fd_grad(critic_loss, q0), cfg.critic_lr, new.q_params)):
        expected = _adam_first_step(old, grad, lr)
        checked = 0
        for e, g, n in zip(*(jax.tree.leaves(t) for t in (expected, grad, _np(got)))):
            clear = np.abs(g) > 1e-6  # (dead ReLU units have exactly zero gradients: no step)
            checked += clear.sum()
            np.testing.assert_allclose(n[clear], e[clear], atol=1e-6)
        assert checked > 0.7 * sum(x.size for x in jax.tree.leaves(grad))
    # Polyak: target <- (1 - tau) target + tau * (the updated critics).
    expected_target = jax.tree.map(lambda t, q: (1 - cfg.tau) * t + cfg.tau * q, tq0, _np(new.q_params))
    for e, n in zip(jax.tree.leaves(expected_target), jax.tree.leaves(_np(new.target_q_params))):
        np.testing.assert_allclose(n, e, atol=1e-6)

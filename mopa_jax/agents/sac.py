"""Soft Actor-Critic with the semi-MDP target used by MoPA-SAC.

Losses follow Haarnoja et al. (2018) with automatic temperature tuning; the critic target is the
semi-MDP form of paper Alg. 1 (the original's `use_smdp_update`, clvrai/mopa-rl, `rl/sac_agent.py`), where an
option of H primitive steps (a motion-plan execution) is discounted by ``gamma**H``:

    y = reward_scale * R + gamma**H * (1 - done) * (min_i Q'_i(s', a') - alpha * log pi(a'|s')),
    a' ~ pi(.|s'),

with H = 1 for a direct step or a failed plan (the plain-SAC baselines store H = 1 always).

One update follows the original's order (clvrai/mopa-rl, `rl/sac_agent.py`, `_update_network`): the
temperature step first, then the actor loss with the *new* alpha and the min of the two critics, then both
critics (0.5 * MSE each) on the same batch, then a Polyak update of the target critics. As in the original, all
losses are computed from the pre-update actor and critic parameters (it evaluates every loss
before stepping any optimiser), and the actor and temperature losses share one action sample.
The temperature loss is ``-log_alpha * (log pi + target_entropy)`` (gradient on log alpha), the form
of Haarnoja et al.'s reference code. The original MoPA code uses ``-alpha * (log pi + target_entropy)``
with ``alpha = exp(log_alpha)``, whose gradient on log alpha is the same times alpha. Both step log alpha
with Adam (lr 3e-4), which divides the gradient by its running RMS, so the factor alpha cancels except
through Adam's epsilon and while alpha changes within Adam's averaging window: both lower log alpha by
about lr per update while the entropy stays on one side of the target. We keep the log form (the
tests pin it: tests/agents/test_sac.py re-computes one update in numpy).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mopa_jax import replay as replay_lib
from mopa_jax.agents.agent import ActorCriticConfig, Agent
from mopa_jax.agents.networks import Params, SACNetworks, make_sac_networks
from mopa_jax.replay import Transition


@dataclass(frozen=True)
class SACConfig(ActorCriticConfig):
    """SAC hyperparameters: the shared ones (`ActorCriticConfig`) and the temperature's (defaults: paper Table 2,
    appendix C; the initial alpha 1.0 is the original's, clvrai/mopa-rl, `config/__init__.py`).

    ``target_entropy=None`` means ``-action_size``. ``discrete_actions > 0``
    (MoPA-SAC Discrete; set by the trainer, not a flag) appends a one-hot choice of that many classes to
    the action, so the default entropy target becomes ``-(d + discrete_actions)`` as in the original.
    """

    alpha_lr: float = 3e-4
    init_alpha: float = 1.0
    target_entropy: float | None = None
    discrete_actions: int = 0

    def __post_init__(self):
        super().__post_init__()
        for name in ("alpha_lr", "init_alpha"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.discrete_actions < 0:
            raise ValueError(f"discrete_actions must be >= 0, got {self.discrete_actions}")

    def resolved_target_entropy(self, action_size: int) -> float:
        """The entropy target: ``target_entropy`` or ``-action_size``."""
        return -float(action_size) if self.target_entropy is None else float(self.target_entropy)


@struct.dataclass
class SACState:
    """All learner state. Params are flax variable dicts; ``log_alpha`` and ``step`` are scalars."""

    policy_params: Params
    q_params: Params
    target_q_params: Params
    log_alpha: jax.Array
    policy_opt_state: optax.OptState
    q_opt_state: optax.OptState
    alpha_opt_state: optax.OptState
    step: jax.Array


@struct.dataclass
class SACMetrics:
    """Per-update scalars (averaged over updates by ``sac_update_many``)."""

    critic_loss: jax.Array
    actor_loss: jax.Array
    alpha_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array  # -mean log pi(u|s) of fresh samples
    q_mean: jax.Array  # mean of both critics on the batch
    target_q_mean: jax.Array  # mean SMDP target y
    finite: jax.Array  # bool, all losses finite (all updates, for sac_update_many)


def make_networks(config: SACConfig, obs_size: int, action_size: int) -> SACNetworks:
    """The networks described by ``config``."""
    return make_sac_networks(obs_size, action_size, config.hidden, config.policy_hidden, config.discrete_actions,
                             config.critic_layer_norm)


def _optimizers(config: SACConfig) -> tuple[optax.GradientTransformation, ...]:
    """(actor, critic, temperature) Adam optimisers."""
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.alpha_lr)


def init_sac_state(key: jax.Array, config: SACConfig, obs_size: int, action_size: int) -> SACState:
    """Fresh learner state; target critics start as copies of the critics."""
    networks = make_networks(config, obs_size, action_size)
    key_policy, key_q = jax.random.split(key)
    policy_params = networks.init_policy(key_policy)
    q_params = networks.init_q(key_q)
    log_alpha = jnp.asarray(jnp.log(config.init_alpha), jnp.float32)
    policy_opt, q_opt, alpha_opt = _optimizers(config)
    return SACState(
        policy_params=policy_params,
        q_params=q_params,
        target_q_params=q_params,
        log_alpha=log_alpha,
        policy_opt_state=policy_opt.init(policy_params),
        q_opt_state=q_opt.init(q_params),
        alpha_opt_state=alpha_opt.init(log_alpha),
        step=jnp.int32(0),
    )


def smdp_discount(gamma: float, steps: jax.Array) -> jax.Array:
    """``gamma**H`` for option lengths ``steps`` (any shape, float or int; H = 1 is plain SAC)."""
    return jnp.power(gamma, jnp.asarray(steps, jnp.float32))


def smdp_target(
    reward: jax.Array,
    done: jax.Array,
    steps: jax.Array,
    next_q_min: jax.Array,
    next_log_prob: jax.Array,
    alpha: jax.Array,
    gamma: float,
    reward_scale: float,
) -> jax.Array:
    """Semi-MDP soft target ``scale * r + gamma**H * (1 - done) * (min Q' - alpha * log pi)``.

    All inputs broadcast (typically ``(B,)``); returns their broadcast shape.
    """
    soft_value = next_q_min - alpha * next_log_prob
    return reward_scale * reward + smdp_discount(gamma, steps) * (1.0 - done) * soft_value


def critic_loss(
    q_params: Params,
    target_q_params: Params,
    policy_params: Params,
    alpha: jax.Array,
    batch: Transition,
    key: jax.Array,
    networks: SACNetworks,
    config: SACConfig,
) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """Sum over the two critics of ``0.5 * mean((Q_i(s, u) - y)^2)``; y is a constant.

    Returns:
      ``(loss, (q_mean, target_mean))``.
    """
    next_u, next_log_prob = networks.sample_action(policy_params, batch.next_obs, key)
    next_q_min = jnp.min(networks.q_apply(target_q_params, batch.next_obs, next_u), axis=-1)
    target = jax.lax.stop_gradient(
        smdp_target(
            batch.reward,
            batch.done,
            batch.steps,
            next_q_min,
            next_log_prob,
            alpha,
            config.gamma,
            config.reward_scale,
        )
    )
    q = networks.q_apply(q_params, batch.obs, batch.action)  # (B, 2)
    loss = jnp.sum(0.5 * jnp.mean((q - target[:, None]) ** 2, axis=0))
    return loss, (jnp.mean(q), jnp.mean(target))


def actor_loss(
    policy_params: Params,
    q_params: Params,
    alpha: jax.Array,
    obs: jax.Array,
    key: jax.Array,
    networks: SACNetworks,
) -> tuple[jax.Array, jax.Array]:
    """``mean(alpha * log pi(u|s) - min_i Q_i(s, u))``, ``u ~ pi(s)`` reparameterised.

    Returns:
      ``(loss, log_prob)`` with ``log_prob`` of shape ``(B,)``.
    """
    u, log_prob = networks.sample_action(policy_params, obs, key)
    q_min = jnp.min(networks.q_apply(q_params, obs, u), axis=-1)
    return jnp.mean(alpha * log_prob - q_min), log_prob


def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """``-mean(log_alpha * (log pi + target_entropy))``: lowers alpha while entropy > target."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


def sac_update(
    state: SACState, batch: Transition, key: jax.Array, config: SACConfig
) -> tuple[SACState, SACMetrics]:
    """One SAC update on ``batch`` (leading dim B). ``config`` is static under jit."""
    obs_size, action_size = batch.obs.shape[-1], batch.action.shape[-1]
    networks = make_networks(config, obs_size, action_size)
    policy_opt, q_opt, alpha_opt = _optimizers(config)
    key_actor, key_critic = jax.random.split(key)

    # Temperature step; the actor loss reuses the same action sample (same key).
    _, log_prob = networks.sample_action(state.policy_params, batch.obs, key_actor)
    alpha_l, alpha_grad = jax.value_and_grad(alpha_loss)(
        state.log_alpha, log_prob, config.resolved_target_entropy(action_size)
    )
    alpha_updates, alpha_opt_state = alpha_opt.update(alpha_grad, state.alpha_opt_state)
    log_alpha = optax.apply_updates(state.log_alpha, alpha_updates)
    alpha = jnp.exp(log_alpha)

    # Actor and critic losses, both on the pre-update parameters, with the new alpha.
    (actor_l, log_prob), policy_grad = jax.value_and_grad(actor_loss, has_aux=True)(
        state.policy_params, state.q_params, alpha, batch.obs, key_actor, networks
    )
    (critic_l, (q_mean, target_mean)), q_grad = jax.value_and_grad(critic_loss, has_aux=True)(
        state.q_params,
        state.target_q_params,
        state.policy_params,
        alpha,
        batch,
        key_critic,
        networks,
        config,
    )
    policy_updates, policy_opt_state = policy_opt.update(policy_grad, state.policy_opt_state)
    q_updates, q_opt_state = q_opt.update(q_grad, state.q_opt_state)
    q_params = optax.apply_updates(state.q_params, q_updates)
    target_q_params = optax.incremental_update(q_params, state.target_q_params, config.tau)

    new_state = state.replace(
        policy_params=optax.apply_updates(state.policy_params, policy_updates),
        q_params=q_params,
        target_q_params=target_q_params,
        log_alpha=log_alpha,
        policy_opt_state=policy_opt_state,
        q_opt_state=q_opt_state,
        alpha_opt_state=alpha_opt_state,
        step=state.step + 1,
    )
    losses = jnp.stack([critic_l, actor_l, alpha_l])
    metrics = SACMetrics(
        critic_loss=critic_l,
        actor_loss=actor_l,
        alpha_loss=alpha_l,
        alpha=alpha,
        entropy=-jnp.mean(log_prob),
        q_mean=q_mean,
        target_q_mean=target_mean,
        finite=jnp.all(jnp.isfinite(losses)),
    )
    return new_state, metrics


def sac_update_many(
    state: SACState,
    replay_state: replay_lib.ReplayState,
    key: jax.Array,
    config: SACConfig,
    num_updates: int,
    batch_sharding: jax.sharding.Sharding | None = None,
) -> tuple[SACState, SACMetrics]:
    """``num_updates`` updates, each on a fresh uniform replay batch, in one ``lax.scan``.

    ``config`` and ``num_updates`` are static under jit. ``batch_sharding`` (e.g. the batch axis split
    across a device mesh, `mopa_jax.parallel`) places each sampled batch, so the losses are computed
    data-parallel and jit sums the gradients across devices. Returns the final state and metrics
    averaged over the updates (``finite`` is the AND over all updates).
    """
    return scan_updates(partial(sac_update, config=config), state, replay_state, key, config.batch_size,
                        num_updates, batch_sharding)


def scan_updates(update: Callable, state: Any, replay_state: replay_lib.ReplayState, key: jax.Array,
                 batch_size: int, num_updates: int, batch_sharding: jax.sharding.Sharding | None = None
                 ) -> tuple[Any, Any]:
    """`num_updates` calls of `update(state, batch, key) -> (state, metrics)` on fresh uniform replay batches
    in one ``lax.scan`` (shared by SAC and TD3). Metrics are averaged; ``finite`` is the AND over updates."""
    if num_updates < 1:
        raise ValueError(f"num_updates must be >= 1, got {num_updates}")

    def one_update(carry, step_key: jax.Array):
        key_sample, key_update = jax.random.split(step_key)
        batch = replay_lib.sample(replay_state, key_sample, batch_size)
        if batch_sharding is not None:
            batch = jax.lax.with_sharding_constraint(batch, batch_sharding)
        return update(carry, batch, key_update)

    state, metrics = jax.lax.scan(one_update, state, jax.random.split(key, num_updates))
    finite = jnp.all(metrics.finite)
    return state, jax.tree.map(partial(jnp.mean, axis=0), metrics).replace(finite=finite)


def sac_config(sac: SACConfig, discrete_actions: int = 0) -> SACConfig:
    """The trainer's SAC config: `sac`, with a discrete head of `discrete_actions` classes if > 0."""
    return dataclasses.replace(sac, discrete_actions=discrete_actions) if discrete_actions else sac


SAC = Agent(make_config=sac_config, make_networks=make_networks, init=init_sac_state, update_many=sac_update_many)

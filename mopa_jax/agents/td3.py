"""TD3 with the semi-MDP target, for MoPA-TD3 (the paper's RL-algorithm ablation, appendix A.6).

Fujimoto et al. (2018): a deterministic actor ``mu(s) = tanh(mean(s))`` and twin critics. The critic
target is SAC's semi-MDP target (`sac.smdp_target`, the discount gamma**H of paper Alg. 1) without the entropy
term, on a target action with target policy smoothing:

    a' = clip(mu'(s') + clip(target_noise * eps, -noise_clip, noise_clip), -1, 1),  eps ~ N(0, I),
    y  = reward_scale * R + gamma**H * (1 - done) * min_i Q'_i(s', a').

Each update steps both critics (0.5 * MSE each, as SAC here); every ``policy_delay``-th update (the
2nd, 4th, ...) also steps the actor on ``-mean Q_1(s, mu(s))`` with the just-updated critics and
moves the target actor and target critics by Polyak averaging (delayed policy updates). Exploration
adds ``N(0, action_noise)`` to ``mu(s)`` and clips to [-1, 1] (`TD3Networks.sample_action`). The original
code's values (clvrai/mopa-rl, `config/__init__.py`, used by `rl/td3_agent.py`): target noise 0.2, noise clip
0.5, action noise 0.1; the delay (2) and the rest are TD3's and SAC's defaults. TD3's own knobs are declared
once, in `TD3Settings` (the trainer's `--td3-*` flags); `TD3Config` adds the hyperparameters shared with SAC.
Same replay and transitions as SAC; the actor reuses SAC's policy network (its log-std head is unused), so the
collector is shared.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mopa_jax import replay as replay_lib
from mopa_jax.agents.agent import ActorCriticConfig, Agent
from mopa_jax.agents.networks import Params, PolicyModule, SACNetworks, TwinQModule
from mopa_jax.agents.sac import SACConfig, scan_updates, smdp_target
from mopa_jax.config import check
from mopa_jax.replay import Transition


@dataclass(frozen=True)
class TD3Settings:
    """TD3's own knobs (the hyperparameters shared with SAC are `SACConfig`'s); the trainer's flags `--td3-<name>`.

    Attributes:
      target_noise / noise_clip: the target policy smoothing noise (std) and its clip.
      action_noise: the exploration noise (std, in policy-output units).
      policy_delay: critic updates per actor (and target) update.
    """

    FLAG_PREFIX: ClassVar[str] = "td3_"

    target_noise: float = 0.2
    noise_clip: float = 0.5
    action_noise: float = 0.1
    policy_delay: int = 2

    def __post_init__(self) -> None:
        for name in ("target_noise", "noise_clip", "action_noise"):
            check(self, name, getattr(self, name) >= 0, ">= 0")
        check(self, "policy_delay", self.policy_delay >= 1, ">= 1")


@dataclass(frozen=True)
class TD3Config(ActorCriticConfig, TD3Settings):
    """TD3 hyperparameters: the shared ones (`ActorCriticConfig`; `from_sac` copies them from a `SACConfig`) and
    TD3's own (`TD3Settings`)."""

    def __post_init__(self):
        ActorCriticConfig.__post_init__(self)
        TD3Settings.__post_init__(self)

    @classmethod
    def from_sac(cls, sac: SACConfig, **td3_fields) -> "TD3Config":
        """The shared hyperparameters of ``sac`` plus the TD3-only ``td3_fields``."""
        shared = {f.name: getattr(sac, f.name) for f in dataclasses.fields(ActorCriticConfig)}
        return cls(**{**shared, **td3_fields})


@dataclass(frozen=True)
class TD3Networks(SACNetworks):
    """SAC's policy and critic modules used as TD3's actor ``tanh(mean)`` and twin critics."""

    action_noise: float = 0.1

    def sample_action(self, params: Params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Exploration action ``clip(mu(s) + N(0, action_noise), -1, 1)``, ``(..., act)``, and a zero log-prob."""
        mu = self.deterministic_action(params, obs)
        u = jnp.clip(mu + self.action_noise * jax.random.normal(key, mu.shape, mu.dtype), -1.0, 1.0)
        return u, jnp.zeros(mu.shape[:-1], mu.dtype)


def make_networks(config: TD3Config, obs_size: int, action_size: int) -> TD3Networks:
    """The actor and twin critics described by ``config``."""
    policy_hidden = config.hidden if config.policy_hidden is None else config.policy_hidden
    return TD3Networks(policy=PolicyModule(action_size=action_size, hidden=tuple(policy_hidden)),
                       q=TwinQModule(hidden=tuple(config.hidden), layer_norm=config.critic_layer_norm),
                       obs_size=obs_size, action_size=action_size, action_noise=config.action_noise)


@struct.dataclass
class TD3State:
    """All TD3 learner state (``step`` counts critic updates)."""

    policy_params: Params
    target_policy_params: Params
    q_params: Params
    target_q_params: Params
    policy_opt_state: optax.OptState
    q_opt_state: optax.OptState
    step: jax.Array


@struct.dataclass
class TD3Metrics:
    """Per-update scalars (averaged by ``td3_update_many``)."""

    critic_loss: jax.Array
    actor_loss: jax.Array  # -mean Q_1(s, mu(s)), also on updates that do not step the actor
    actor_updated: jax.Array  # 1.0 on delayed actor updates (its mean is the fraction)
    q_mean: jax.Array
    target_q_mean: jax.Array
    finite: jax.Array


def init_td3_state(key: jax.Array, config: TD3Config, obs_size: int, action_size: int) -> TD3State:
    """Fresh learner state; the targets start as copies."""
    networks = make_networks(config, obs_size, action_size)
    key_policy, key_q = jax.random.split(key)
    policy_params, q_params = networks.init_policy(key_policy), networks.init_q(key_q)
    return TD3State(policy_params=policy_params, target_policy_params=policy_params, q_params=q_params,
                    target_q_params=q_params, policy_opt_state=optax.adam(config.actor_lr).init(policy_params),
                    q_opt_state=optax.adam(config.critic_lr).init(q_params), step=jnp.int32(0))


def smoothed_target_action(networks: TD3Networks, target_policy_params: Params, next_obs: jax.Array,
                           key: jax.Array, target_noise: float, noise_clip: float) -> jax.Array:
    """Target policy smoothing: ``clip(mu'(s') + clip(target_noise * eps, -c, c), -1, 1)``, ``(B, act)``."""
    mu = networks.deterministic_action(target_policy_params, next_obs)
    noise = jnp.clip(target_noise * jax.random.normal(key, mu.shape, mu.dtype), -noise_clip, noise_clip)
    return jnp.clip(mu + noise, -1.0, 1.0)


def critic_loss(q_params: Params, target_q_params: Params, target_policy_params: Params, batch: Transition,
                key: jax.Array, networks: TD3Networks, config: TD3Config
                ) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """Sum over the two critics of ``0.5 * mean((Q_i(s, u) - y)^2)``; returns ``(loss, (q_mean, y_mean))``."""
    next_u = smoothed_target_action(networks, target_policy_params, batch.next_obs, key, config.target_noise,
                                    config.noise_clip)
    next_q_min = jnp.min(networks.q_apply(target_q_params, batch.next_obs, next_u), axis=-1)
    # SAC's semi-MDP target with no entropy term (a deterministic target policy: log-prob and alpha 0).
    target = jax.lax.stop_gradient(smdp_target(batch.reward, batch.done, batch.steps, next_q_min, 0.0, 0.0,
                                               config.gamma, config.reward_scale))
    q = networks.q_apply(q_params, batch.obs, batch.action)
    loss = jnp.sum(0.5 * jnp.mean((q - target[:, None]) ** 2, axis=0))
    return loss, (jnp.mean(q), jnp.mean(target))


def actor_loss(policy_params: Params, q_params: Params, obs: jax.Array, networks: TD3Networks) -> jax.Array:
    """``-mean Q_1(s, mu(s))``."""
    u = networks.deterministic_action(policy_params, obs)
    return -jnp.mean(networks.q_apply(q_params, obs, u)[..., 0])


def td3_update(state: TD3State, batch: Transition, key: jax.Array, config: TD3Config) -> tuple[TD3State, TD3Metrics]:
    """One critic update, plus the actor and target updates when ``(step + 1) % policy_delay == 0``."""
    networks = make_networks(config, batch.obs.shape[-1], batch.action.shape[-1])
    policy_opt, q_opt = optax.adam(config.actor_lr), optax.adam(config.critic_lr)

    (critic_l, (q_mean, target_mean)), q_grad = jax.value_and_grad(critic_loss, has_aux=True)(
        state.q_params, state.target_q_params, state.target_policy_params, batch, key, networks, config)
    q_updates, q_opt_state = q_opt.update(q_grad, state.q_opt_state)
    q_params = optax.apply_updates(state.q_params, q_updates)
    step = state.step + 1
    update_actor = step % config.policy_delay == 0

    def delayed(_):
        actor_l, grad = jax.value_and_grad(actor_loss)(state.policy_params, q_params, batch.obs, networks)
        updates, policy_opt_state = policy_opt.update(grad, state.policy_opt_state)
        policy_params = optax.apply_updates(state.policy_params, updates)
        return (policy_params, policy_opt_state,
                optax.incremental_update(policy_params, state.target_policy_params, config.tau),
                optax.incremental_update(q_params, state.target_q_params, config.tau), actor_l)

    def skip(_):
        actor_l = actor_loss(state.policy_params, q_params, batch.obs, networks)
        return (state.policy_params, state.policy_opt_state, state.target_policy_params, state.target_q_params,
                actor_l)

    policy_params, policy_opt_state, target_policy_params, target_q_params, actor_l = jax.lax.cond(
        update_actor, delayed, skip, None)
    new_state = state.replace(policy_params=policy_params, target_policy_params=target_policy_params,
                              q_params=q_params, target_q_params=target_q_params,
                              policy_opt_state=policy_opt_state, q_opt_state=q_opt_state, step=step)
    metrics = TD3Metrics(critic_loss=critic_l, actor_loss=actor_l, actor_updated=update_actor.astype(jnp.float32),
                         q_mean=q_mean, target_q_mean=target_mean,
                         finite=jnp.isfinite(critic_l) & jnp.isfinite(actor_l))
    return new_state, metrics


def td3_update_many(state: TD3State, replay_state: replay_lib.ReplayState, key: jax.Array, config: TD3Config,
                    num_updates: int, batch_sharding: jax.sharding.Sharding | None = None
                    ) -> tuple[TD3State, TD3Metrics]:
    """``num_updates`` updates on fresh uniform replay batches in one ``lax.scan`` (metrics averaged).

    ``batch_sharding`` places each sampled batch (data-parallel losses, as `sac.sac_update_many`)."""
    return scan_updates(partial(td3_update, config=config), state, replay_state, key, config.batch_size,
                        num_updates, batch_sharding)


def td3_config(sac: SACConfig, discrete_actions: int = 0, **settings) -> TD3Config:
    """The trainer's TD3 config: the shared hyperparameters of `sac` plus the TD3 `settings` (`TD3Config` fields)."""
    if discrete_actions:
        raise ValueError("TD3 has no discrete action head")
    return TD3Config.from_sac(sac, **settings)


TD3 = Agent(make_config=td3_config, make_networks=make_networks, init=init_td3_state, update_many=td3_update_many,
            settings="td3", eval_deterministic=True)

"""SAC networks: tanh-squashed Gaussian policy and twin Q critic (flax.linen MLPs).

The policy outputs ``u = tanh(x)``, ``x ~ N(mean, exp(log_std))``, the bounded output that the
MoPA rescaling f(u) of paper Eq. (1) consumes (paper Sec. 3.4). Its log-density uses the change
of variables ``log pi(u) = log N(x) - sum_i log(1 - tanh(x_i)^2)`` (Haarnoja et al. 2018,
Appendix C, Eq. 21), written in the stable form ``2 (log 2 - x - softplus(-2x))``.

Architecture and initialisation follow the original code (clvrai/mopa-rl, `rl/policies/mlp_actor_critic.py`
and the `fanin_init` of `rl/policies/utils.py`; the paper says 3 layers of 256 in Sec. 3.4, 2 in Table 2): ReLU
MLPs, separate linear heads for mean and log-std, log-std clamped to [-10, 2]; hidden kernels
``U(+-1/sqrt(fan))`` with the original's fan = the layer's *output* width (it read the first dim
of a PyTorch ``(out, in)`` weight), hidden biases 0.1, output layers ``U(+-1e-3)``. The original
actor has 3 hidden layers and the critics 2; both are configurable here (default (256, 256)).

`HybridSACNetworks` (MoPA-SAC Discrete, paper Sec. 4.2) adds a categorical head: the action is
``u ⊕ one_hot(k)``, ``k`` drawn with a straight-through Gumbel-softmax (Jang et al. 2017; temperature
1.0 as in the paper's appendix C; clvrai/mopa-rl, `rl/policies/distributions.py`), and
``log pi = log pi(u) + log p(k)``; the critics see the one-hot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -10.0
LOG_STD_MAX = 2.0
_OUTPUT_INIT_SCALE = 1e-3
_HIDDEN_BIAS = 0.1

Params = Any


def _hidden_kernel_init(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    bound = 1.0 / math.sqrt(shape[-1])
    return jax.random.uniform(key, shape, dtype, -bound, bound)


_output_init = nn.initializers.uniform(scale=2 * _OUTPUT_INIT_SCALE)


def _output_uniform(key: jax.Array, shape: Sequence[int], dtype=jnp.float32) -> jax.Array:
    # nn.initializers.uniform samples [0, scale); shift to [-1e-3, 1e-3).
    return _output_init(key, shape, dtype) - _OUTPUT_INIT_SCALE


class MLPTorso(nn.Module):
    """ReLU MLP, ``(..., in) -> (..., hidden[-1])``; ``layer_norm`` puts a LayerNorm before each ReLU."""

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.Dense(
                width,
                kernel_init=_hidden_kernel_init,
                bias_init=nn.initializers.constant(_HIDDEN_BIAS),
            )(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return x


def _output_dense(features: int, name: str) -> nn.Dense:
    return nn.Dense(features, kernel_init=_output_uniform, bias_init=_output_uniform, name=name)


class PolicyModule(nn.Module):
    """Pre-tanh Gaussian parameters: ``obs (..., obs) -> (mean, log_std)``, each ``(..., act)``."""

    action_size: int
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = MLPTorso(self.hidden)(obs)
        mean = _output_dense(self.action_size, "mean")(h)
        log_std = _output_dense(self.action_size, "log_std")(h)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class HybridPolicyModule(nn.Module):
    """``obs (..., obs) -> (mean, log_std, logits)``: a Gaussian head ``(..., act)`` and ``(..., discrete)`` logits."""

    action_size: int
    discrete_size: int
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        h = MLPTorso(self.hidden)(obs)
        mean = _output_dense(self.action_size, "mean")(h)
        log_std = _output_dense(self.action_size, "log_std")(h)
        logits = _output_dense(self.discrete_size, "logits")(h)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX), logits


class TwinQModule(nn.Module):
    """Two independent Q heads on ``obs ⊕ action``: ``(..., obs), (..., act) -> (..., 2)``.

    ``layer_norm`` (`--critic-layer-norm`, not in the paper or the original code) normalises every hidden layer
    before its ReLU, which bounds |Q| by the output layer's weight norm and so the critic's extrapolation to
    actions the replay lacks (Ball et al. 2023, "Efficient Online Reinforcement Learning with Offline Data",
    Sec. 3.2).
    """

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        qs = [
            _output_dense(1, f"q{i}_out")(MLPTorso(self.hidden, self.layer_norm, name=f"q{i}_torso")(x))
            for i in range(2)
        ]
        return jnp.concatenate(qs, axis=-1)


def tanh_log_det(pre_tanh: jax.Array) -> jax.Array:
    """Elementwise ``log(1 - tanh(x)^2)``, stable for large ``|x|``; same shape as ``pre_tanh``."""
    return 2.0 * (math.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))


def tanh_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, pre_tanh: jax.Array) -> jax.Array:
    """Log-density of ``u = tanh(pre_tanh)`` under the squashed Gaussian, ``(..., act)->(...)``."""
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gauss = -0.5 * z**2 - log_std - 0.5 * math.log(2.0 * math.pi)
    return jnp.sum(gauss - tanh_log_det(pre_tanh), axis=-1)


def tanh_gaussian_sample(
    mean: jax.Array, log_std: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised ``u = tanh(mean + std * eps)``, ``(..., act)``, and log-prob ``(...)``."""
    pre_tanh = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(pre_tanh), tanh_gaussian_log_prob(mean, log_std, pre_tanh)


def gumbel_softmax_sample(logits: jax.Array, key: jax.Array, temperature: float = 1.0
                          ) -> tuple[jax.Array, jax.Array]:
    """Straight-through Gumbel-softmax: a one-hot sample ``(..., n)`` (gradients of the soft sample) and
    ``log p(k)`` of the drawn class, ``(...)``."""
    soft = jax.nn.softmax((logits + jax.random.gumbel(key, logits.shape, logits.dtype)) / temperature, axis=-1)
    hard = jax.nn.one_hot(jnp.argmax(soft, axis=-1), logits.shape[-1], dtype=logits.dtype)
    sample = hard + (soft - jax.lax.stop_gradient(soft))  # exactly one-hot forward, soft gradients backward
    return sample, jnp.sum(hard * jax.nn.log_softmax(logits, axis=-1), axis=-1)


@dataclass(frozen=True)
class SACNetworks:
    """The policy and twin-critic modules, with pure init/apply helpers (Brax-style container)."""

    policy: PolicyModule
    q: TwinQModule
    obs_size: int
    action_size: int

    def init_policy(self, key: jax.Array) -> Params:
        """Fresh policy parameters."""
        return self.policy.init(key, jnp.zeros((1, self.obs_size)))

    def init_q(self, key: jax.Array) -> Params:
        """Fresh twin-critic parameters."""
        return self.q.init(key, jnp.zeros((1, self.obs_size)), jnp.zeros((1, self.action_size)))

    def policy_apply(self, params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``obs (..., obs_size) -> (mean, log_std)``, each ``(..., action_size)``."""
        return self.policy.apply(params, obs)

    def q_apply(self, params: Params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``obs (..., obs_size), action (..., action_size) -> (..., 2)`` twin Q-values."""
        return self.q.apply(params, obs, action)

    def sample_action(
        self, params: Params, obs: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Stochastic ``u in (-1, 1)``, ``(..., action_size)``, and ``log pi(u|obs)``, ``(...)``."""
        mean, log_std = self.policy_apply(params, obs)
        return tanh_gaussian_sample(mean, log_std, key)

    def deterministic_action(self, params: Params, obs: jax.Array) -> jax.Array:
        """``tanh(mean)``, ``(..., action_size)``."""
        mean, _ = self.policy_apply(params, obs)
        return jnp.tanh(mean)


@dataclass(frozen=True)
class HybridSACNetworks(SACNetworks):
    """SAC networks over ``u ⊕ one_hot(k)``: ``action_size`` counts both parts (the critic's input)."""

    discrete_size: int = 2
    temperature: float = 1.0

    def sample_action(self, params: Params, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(u ⊕ one_hot(k), log pi(u|obs) + log p(k|obs))``, shapes ``(..., action_size)`` and ``(...)``."""
        mean, log_std, logits = self.policy_apply(params, obs)
        key_u, key_k = jax.random.split(key)
        u, log_prob_u = tanh_gaussian_sample(mean, log_std, key_u)
        k, log_prob_k = gumbel_softmax_sample(logits, key_k, self.temperature)
        return jnp.concatenate([u, k], axis=-1), log_prob_u + log_prob_k

    def deterministic_action(self, params: Params, obs: jax.Array) -> jax.Array:
        """``tanh(mean) ⊕ one_hot(argmax logits)``, ``(..., action_size)``."""
        mean, _, logits = self.policy_apply(params, obs)
        k = jax.nn.one_hot(jnp.argmax(logits, axis=-1), self.discrete_size, dtype=mean.dtype)
        return jnp.concatenate([jnp.tanh(mean), k], axis=-1)


def make_sac_networks(
    obs_size: int,
    action_size: int,
    hidden: Sequence[int] = (256, 256),
    policy_hidden: Sequence[int] | None = None,
    discrete_size: int = 0,
    critic_layer_norm: bool = False,
) -> SACNetworks:
    """Build the SAC networks; ``policy_hidden`` defaults to ``hidden`` (original: 3 x 256).

    ``discrete_size > 0`` gives `HybridSACNetworks` whose last ``discrete_size`` of ``action_size``
    entries are the one-hot discrete choice; ``critic_layer_norm`` as `TwinQModule`'s ``layer_norm``.
    """
    policy_hidden = hidden if policy_hidden is None else policy_hidden
    if discrete_size:
        if not 0 < discrete_size < action_size:
            raise ValueError(f"discrete_size must be in (0, action_size = {action_size}), got {discrete_size}")
        return HybridSACNetworks(
            policy=HybridPolicyModule(action_size=action_size - discrete_size, discrete_size=discrete_size,
                                      hidden=tuple(policy_hidden)),
            q=TwinQModule(hidden=tuple(hidden), layer_norm=critic_layer_norm), obs_size=obs_size,
            action_size=action_size, discrete_size=discrete_size)
    return SACNetworks(
        policy=PolicyModule(action_size=action_size, hidden=tuple(policy_hidden)),
        q=TwinQModule(hidden=tuple(hidden), layer_norm=critic_layer_norm),
        obs_size=obs_size,
        action_size=action_size,
    )


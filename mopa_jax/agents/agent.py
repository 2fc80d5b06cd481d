"""`Agent`: what the trainer needs of an RL algorithm, one entry of `mopa_jax.agents.AGENTS` per algorithm."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable


@dataclass(frozen=True)
class Agent:
    """One RL algorithm as the trainer drives it (SAC, TD3); the trainer picks it by the algo's agent name.

    Attributes:
      make_config: `(sac: SACConfig, discrete_actions: int, **settings) -> config`: the agent's hyperparameters
        from the shared ones (`TrainConfig.sac`), the discrete head's size (MoPA-SAC Discrete; 0 = none) and the
        fields of its own settings group.
      make_networks: `(config, obs_size, action_size) -> networks` (with `sample_action` / `deterministic_action`).
      init: `(key, config, obs_size, action_size) -> state`, a state with `policy_params`.
      update_many: `(state, replay_state, key, config, num_updates, batch_sharding) -> (state, metrics)`, metrics
        with `finite` (and `critic_loss`, `actor_loss`; `alpha`, `entropy` where the agent has them).
      settings: the `TrainConfig` attribute holding the agent's own settings (e.g. "td3"), or None.
      eval_deterministic: evaluated with its deterministic action even by the MoPA systems (whose SAC evaluates
        the stochastic policy).
    """

    make_config: Callable[..., Any]
    make_networks: Callable[[Any, int, int], Any]
    init: Callable[..., Any]
    update_many: Callable[..., tuple[Any, Any]]
    settings: str | None = None
    eval_deterministic: bool = False

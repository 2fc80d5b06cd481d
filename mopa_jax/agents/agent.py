"""`Agent`: what the trainer needs of an RL algorithm, one entry of `mopa_jax.agents.AGENTS` per algorithm; and
`ActorCriticConfig`, the hyperparameters every agent shares (`SACConfig` and `TD3Config` extend it)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable


@dataclass(frozen=True)
class ActorCriticConfig:
    """The hyperparameters SAC and TD3 share (defaults: paper Table 2, appendix C).

    ``policy_hidden=None`` means ``hidden`` (the original actor uses (256, 256, 256), its critics (256, 256)).
    ``critic_layer_norm`` (`--critic-layer-norm`; off in the paper and the original code) puts a LayerNorm before
    each hidden ReLU of the critics (`networks.TwinQModule`).
    """

    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    policy_hidden: tuple[int, ...] | None = None
    reward_scale: float = 1.0
    critic_layer_norm: bool = False

    def __post_init__(self) -> None:
        # Keep the config hashable (it is a static jit argument) even if lists were passed.
        object.__setattr__(self, "hidden", tuple(self.hidden))
        if self.policy_hidden is not None:
            object.__setattr__(self, "policy_hidden", tuple(self.policy_hidden))
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("actor_lr", "critic_lr", "reward_scale"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        for name in ("hidden", "policy_hidden"):
            widths = getattr(self, name)
            if widths is not None and (not widths or any(w < 1 for w in widths)):
                raise ValueError(f"{name} must be a non-empty tuple of positive ints, got {widths}")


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

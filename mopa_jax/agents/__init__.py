"""The RL agents of MoPA-RL: SAC (tanh-Gaussian policy, twin Q, the SMDP update) and TD3, behind one `Agent`
protocol; `AGENTS` maps the algorithm table's agent names (`train_config.Algorithm.agent`) to them."""

from mopa_jax.agents.agent import ActorCriticConfig, Agent

from mopa_jax.agents.networks import SACNetworks, make_sac_networks
from mopa_jax.agents.sac import (
    SACConfig,
    SACMetrics,
    SACState,
    actor_loss,
    alpha_loss,
    critic_loss,
    init_sac_state,
    sac_update,
    sac_update_many,
    smdp_discount,
    smdp_target,
)
from mopa_jax.agents.sac import SAC
from mopa_jax.agents.td3 import TD3

AGENTS: dict[str, Agent] = {"sac": SAC, "td3": TD3}

__all__ = [
    "AGENTS",
    "ActorCriticConfig",
    "Agent",
    "SAC",
    "TD3",
    "SACConfig",
    "SACMetrics",
    "SACNetworks",
    "SACState",
    "actor_loss",
    "alpha_loss",
    "critic_loss",
    "init_sac_state",
    "make_sac_networks",
    "sac_update",
    "sac_update_many",
    "smdp_discount",
    "smdp_target",
]

"""SAC agent for MoPA-RL: networks (tanh-Gaussian policy, twin Q) and the SMDP update."""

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

__all__ = [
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

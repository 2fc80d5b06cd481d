"""`Env.max_step_reward`: no env step of a task earns more than it before the success bonus, and it is tight.

Each task's `_reward` (the original's `compute_reward`: clvrai/mopa-rl, `env/pusher/pusher_obstacle.py`,
`env/sawyer/sawyer_push_obstacle.py`, `env/sawyer/sawyer_lift_obstacle.py`, `env/sawyer/sawyer_assembly_obstacle.py`;
2D Reach is ours) is evaluated on sampled positions of every body and site (and the target joints) of its model,
half spread over 0.3 m, half within 2 mm of one point (where the shaping terms peak), plus Sawyer Lift's grasp
contacts on or off. The reward less its `success_bonus` term stays below the bound and comes within 0.02 of it.
`_reward` reads only positions, so the sampled states need no physics (and nothing is compiled).
"""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import envs

BOUNDS = {"push2d": 0.4, "reach2d": 0.0, "sawyer_push": 0.6, "sawyer_lift": 0.5, "sawyer_assembly": 0.4}
SAMPLES = 4096
CENTER = np.array([0.0, 0.0, 1.25], np.float32)  # Sawyer Lift's z_target: a lifted can at or above it


def _states(env: envs.Env, key: jax.Array) -> dict[str, jax.Array]:
    k_spread, k_x, k_s, k_q, k_grasp = jax.random.split(key, 5)
    m = env.mj_model
    spread = jnp.where(jax.random.bernoulli(k_spread, 0.5, (SAMPLES, 1, 1)), 0.15, 0.001)
    noise = lambda k, n: jax.random.uniform(k, (SAMPLES, n, 3), minval=-1.0, maxval=1.0) * spread  # noqa: E731
    qpos = jax.random.uniform(k_q, (SAMPLES, m.nq), minval=-1.0, maxval=1.0) * spread[:, 0]
    return {"xpos": CENTER + noise(k_x, m.nbody), "site_xpos": CENTER + noise(k_s, m.nsite), "qpos": qpos,
            "grasp": jax.random.bernoulli(k_grasp, 0.5, (SAMPLES,))}


def _shaped_reward(env: envs.Env, state: dict[str, jax.Array]) -> jax.Array:
    """The reward of one sampled state less its success bonus."""
    # Sawyer Lift's grasp test reads the contact list: one can-left finger and one can-right finger contact,
    # touching (dist < includemargin) when `grasp`.
    can, left, right = (getattr(env, name, -1) for name in ("can_geom", "left_finger_geoms", "right_finger_geoms"))
    left, right = (g[0] if isinstance(g, tuple) else g for g in (left, right))
    dist = jnp.where(state["grasp"], -1e-3, 1.0)
    contact = SimpleNamespace(geom=jnp.array([[can, left], [can, right]]), dist=jnp.stack([dist, dist]),
                              includemargin=jnp.zeros(2))
    data = SimpleNamespace(xpos=state["xpos"], site_xpos=state["site_xpos"], qpos=state["qpos"],
                           _impl=SimpleNamespace(contact=contact))
    reward, _, terms = env._reward(data)
    return reward - terms["success_bonus"]


@pytest.mark.parametrize("name", envs.TASK_NAMES)
def test_no_step_earns_more_than_the_max_step_reward_before_the_bonus(name):
    env = envs.make(name)
    assert env.max_step_reward == envs.max_step_reward(name) == BOUNDS[name]
    shaped = np.asarray(jax.vmap(lambda s: _shaped_reward(env, s))(_states(env, jax.random.PRNGKey(0))))
    assert np.all(np.isfinite(shaped))
    assert shaped.max() <= env.max_step_reward + 1e-6
    assert shaped.max() >= env.max_step_reward - 0.02  # tight: the bound is the shaping's peak


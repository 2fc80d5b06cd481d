"""The fixtures that the agents' tests share."""

from typing import Callable

import jax
import jax.numpy as jnp
import pytest

from mopa_jax import replay

# The toy problem of the agents' tests: observation and action sizes, batch size.
OBS_SIZE, ACTION_SIZE, BATCH = 5, 3, 32


def _fixed_batch(key: jax.Array, size: int = BATCH) -> replay.Transition:
    """`size` random SMDP transitions of the toy problem (every fourth terminal, H in [1, 8))."""
    k_obs, k_act, k_rew, k_next, k_steps = jax.random.split(key, 5)
    return replay.Transition(
        obs=jax.random.normal(k_obs, (size, OBS_SIZE)),
        action=jax.random.uniform(k_act, (size, ACTION_SIZE), minval=-1, maxval=1),
        reward=jax.random.normal(k_rew, (size,)),
        next_obs=jax.random.normal(k_next, (size, OBS_SIZE)),
        done=(jnp.arange(size) % 4 == 0).astype(jnp.float32),
        steps=jax.random.randint(k_steps, (size,), 1, 8).astype(jnp.float32),
    )


@pytest.fixture(scope="session")
def fixed_batch() -> Callable[..., replay.Transition]:
    """`fixed_batch(key, size=BATCH)`: random transitions of the toy problem, the same for the same key."""
    return _fixed_batch

"""Shared compiled env functions for tests/envs (MJX compiles are the cost: one reset + one step per task).

Every test that runs a task goes through `compiled(name)`, so each task's vmapped reset and auto-resetting
batch step are traced and compiled once per session, always with the same batch shape (`BATCH[name]`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.envs import Env, EnvState, batch_step, make

# One batch shape per task, used by every test (a different shape would compile again).
BATCH = {"push2d": 8, "sawyer_push": 4, "sawyer_lift": 4, "sawyer_assembly": 4}


@dataclass
class CompiledEnv:
    """A task with its jitted batched functions.

    Attributes:
      env: the task.
      batch: number of envs in every call.
      reset: keys (batch, 2) -> EnvState with a leading batch axis.
      step: (EnvState, targets (batch, action_size)) -> EnvState, auto-resetting (`mopa_jax.envs.batch_step`).
      traces: how many times reset / step were traced (to catch silent recompiles).
    """

    env: Env
    batch: int
    reset: Callable[[jax.Array], EnvState]
    step: Callable[[EnvState, jax.Array], EnvState]
    traces: dict[str, int]

    def reset_seed(self, seed: int) -> EnvState:
        return self.reset(jax.random.split(jax.random.PRNGKey(seed), self.batch))

    def with_qpos(self, state: EnvState, qpos: np.ndarray, qvel: np.ndarray | None = None) -> EnvState:
        """`state` with hand-built (batch, nq) qpos (and qvel, default zeros); the next step runs forward."""
        qpos = jnp.asarray(qpos, jnp.float32)
        qvel = jnp.zeros(qpos.shape[:1] + (self.env.mj_model.nv,), jnp.float32) if qvel is None else jnp.asarray(qvel)
        data = state.mjx_data.replace(qpos=qpos, qvel=qvel)
        return state.replace(mjx_data=data, step_count=jnp.zeros_like(state.step_count))


_CACHE: dict[str, CompiledEnv] = {}


def compiled(name: str) -> CompiledEnv:
    """The session-wide `CompiledEnv` of task `name` (built on first use)."""
    if name not in _CACHE:
        env = make(name)
        traces = {"reset": 0, "step": 0}

        def reset(keys):
            traces["reset"] += 1
            return jax.vmap(env.reset)(keys)

        def step(state, targets):
            traces["step"] += 1
            return batch_step(env, state, targets)

        _CACHE[name] = CompiledEnv(env=env, batch=BATCH[name], reset=jax.jit(reset), step=jax.jit(step),
                                   traces=traces)
    return _CACHE[name]


@pytest.fixture(scope="session")
def get_compiled() -> Callable[[str], CompiledEnv]:
    return compiled

"""Shared compiled env functions for tests/envs (MJX compiles are the cost: one reset + one step per task).

Every test that runs a task goes through `compiled(name)`, so each task's vmapped reset and auto-resetting
batch step are traced and compiled once per session, always with the same batch shape (`BATCH[name]`). The
step is the trainer's own compiled physics step (`mopa_jax.rollout.compile_step_envs`) at the trainer tests'
batch sizes, so the persistent compilation cache serves one program to the env tests, the trainer tests,
the Gymnasium vector env and the benchmarks' quick mode.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import parallel
from mopa_jax.envs import Env, EnvState, make
from mopa_jax.rollout import compile_reset, compile_step_envs

# One batch shape per task, used by every test (a different shape would compile again): the envs of the
# trainer tests (tests/training/tiny.py: TINY on reach2d, SAWYER_TINY) and of the benchmarks'
# quick mode (push2d, tests/test_benchmarks.py).
BATCH = {"push2d": 4, "reach2d": 4, "sawyer_push": 4, "sawyer_lift": 4, "sawyer_assembly": 4}
# Preset overrides of the env tests: push2d at 60-step episodes (its own 400 would make the episode tests long).
# The horizon is data of the compiled step (`EnvState.time_limit`), so every horizon steps the same program.
OVERRIDES = {"push2d": {"horizon": 60}}


@dataclass
class CompiledEnv:
    """A task with its jitted batched functions.

    Attributes:
      env: the task.
      batch: number of envs in every call.
      reset: keys (batch, 2) -> EnvState with a leading batch axis.
      physics: the trainer's compiled `step_envs` (state, targets, stepping, q_ref) -> (state, step results).
    """

    env: Env
    batch: int
    reset: Callable[[jax.Array], EnvState]
    physics: Callable[[EnvState, jax.Array, jax.Array, jax.Array], tuple[EnvState, EnvState]]

    sharding: jax.sharding.Sharding

    def step(self, state: EnvState, targets: jax.Array) -> EnvState:
        """(EnvState, targets (batch, action_size)) -> EnvState, every env stepped and auto-reset."""
        # Inputs placed as the trainer's are (committed, env axis split): one call signature, no re-trace.
        q_ref = state.mjx_data.qpos[:, self.env.robot_qpos_ids]  # a direct step's controller reference
        args = jax.device_put((state, jnp.asarray(targets), jnp.ones((self.batch,), bool), q_ref), self.sharding)
        return self.physics(*args)[0]

    @property
    def traces(self) -> dict[str, int]:
        """Executables compiled for reset / step so far (more than one means a silent recompile)."""
        # `rollout.BatchReset`: its placeholder program (one per task), then the step; its field reset is one
        # jitted function for every task (one executable per state signature).
        return {"reset": self.reset.func.placeholders._cache_size(), "step": self.physics._cache_size()}

    def reset_seed(self, seed: int) -> EnvState:
        return self.reset(jax.random.split(jax.random.PRNGKey(seed), self.batch))

    def with_qpos(self, state: EnvState, qpos: np.ndarray, qvel: np.ndarray | None = None) -> EnvState:
        """`state` with hand-built (batch, nq) qpos (and qvel, default zeros); the next step runs forward. The
        first substep's bias compensation is still `state`'s (a reset state's: within the 0.02 rad reset noise
        of `qpos` for the tests here), not `qpos`'s."""
        qpos = jnp.asarray(qpos, jnp.float32)
        qvel = jnp.zeros(qpos.shape[:1] + (self.env.mj_model.nv,), jnp.float32) if qvel is None else jnp.asarray(qvel)
        data = state.mjx_data.replace(qpos=qpos, qvel=qvel)
        return state.replace(mjx_data=data, step_count=jnp.zeros_like(state.step_count))


_CACHE: dict[str, CompiledEnv] = {}


def compiled(name: str) -> CompiledEnv:
    """The session-wide `CompiledEnv` of task `name` (built on first use)."""
    if name not in _CACHE:
        env = make(name, **OVERRIDES.get(name, {}))
        mesh = parallel.make_mesh(1)
        _CACHE[name] = CompiledEnv(env=env, batch=BATCH[name], reset=compile_reset(env, mesh),
                                   physics=compile_step_envs(env, mesh), sharding=parallel.split_leading(mesh))
    return _CACHE[name]


@pytest.fixture(scope="session")
def get_compiled() -> Callable[[str], CompiledEnv]:
    return compiled

"""One parameterised smoke test over the env registry: build, jit vmapped reset/step, shapes, NaNs, determinism."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.envs import TASK_NAMES, make

OBS_SIZES = {"push2d": 20, "reach2d": 18, "sawyer_push": 40, "sawyer_lift": 35, "sawyer_assembly": 38}
ACTION_SIZES = {"push2d": 4, "reach2d": 4, "sawyer_push": 7, "sawyer_lift": 8, "sawyer_assembly": 7}


@pytest.mark.parametrize("name", TASK_NAMES)
def test_registry_smoke(name, get_compiled):
    c = get_compiled(name)
    env = c.env
    assert env.obs_size == OBS_SIZES[name] and env.action_size == ACTION_SIZES[name]
    s0 = c.reset_seed(0)
    assert s0.obs.shape == (c.batch, env.obs_size) and s0.obs.dtype == jnp.float32
    # Determinism: the same key gives the same episode start, the same targets the same next state.
    again = c.reset_seed(0)
    np.testing.assert_array_equal(np.asarray(s0.obs), np.asarray(again.obs))
    assert not np.array_equal(np.asarray(s0.obs), np.asarray(c.reset_seed(1).obs))

    key = jax.random.PRNGKey(1)
    q = s0.mjx_data.qpos[:, env.robot_qpos_ids]
    u = jax.random.uniform(key, (c.batch, env.action_size), minval=-1.0, maxval=1.0)
    targets = jnp.concatenate([q + env.dq_step * u[:, : env.dof], u[:, env.dof:]], axis=1)
    s1 = c.step(s0, targets)
    s1b = c.step(s0, targets)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(s1b)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    s2 = c.step(s1, targets)
    for s in (s1, s2):
        assert s.obs.shape == (c.batch, env.obs_size)
        assert s.reward.shape == (c.batch,) and s.done.shape == (c.batch,)
        for leaf in jax.tree.leaves(s):
            if jnp.issubdtype(leaf.dtype, jnp.floating):
                assert np.all(np.isfinite(np.asarray(leaf))), name
    np.testing.assert_array_equal(np.asarray(s2.step_count), 2)
    assert c.traces == {"reset": 1, "step": 1}, f"{name} retraced: {c.traces}"


def test_make_returns_one_env_per_configuration():
    """The same resolved preset and options give the same Env object (so its jitted steps are shared)."""
    from mopa_jax.config import TASK_PRESETS

    env = make("push2d", horizon=60)
    preset = TASK_PRESETS["push2d"]().replace(horizon=60)
    assert make("push2d", **{f: getattr(preset, f) for f in preset.__dataclass_fields__}) is env
    assert make("push2d", horizon=61) is not env and make("push2d", horizon=61).horizon == 61
    assert make("push2d") is make("push2d") is not env
    assert make("push2d", physics="full") is not make("push2d")
    # A builder option given at its default is the default configuration (one Env, one compiled physics).
    assert make("push2d", physics="lean") is make("push2d")
    assert make("sawyer_lift", obstacles=True) is make("sawyer_lift") is not make("sawyer_lift", obstacles=False)


def test_horizons_share_one_compiled_physics_and_the_time_limit_is_data(get_compiled):
    """Envs that differ only in the horizon share models and compiled reset / step; each episode ends at its
    own limit, and an auto-reset keeps it."""
    from mopa_jax import parallel
    from mopa_jax.rollout import compile_reset, compile_step_envs

    c = get_compiled("push2d")
    short = make("push2d", horizon=3)
    assert short.physics_env is make("push2d") is c.env.physics_env and short.mj_model is c.env.mj_model
    mesh = parallel.make_mesh(1)
    assert compile_step_envs(short, mesh) is c.physics and compile_reset(short, mesh).func is c.reset.func
    s = compile_reset(short, mesh)(jax.random.split(jax.random.PRNGKey(0), c.batch))
    np.testing.assert_array_equal(np.asarray(s.time_limit), 3)
    truncated = []
    for _ in range(7):
        s = c.step(s, np.asarray(s.mjx_data.qpos[:, short.robot_qpos_ids]))
        truncated.append(np.asarray(s.truncated).tolist())
    assert truncated == [[t in (2, 5)] * c.batch for t in range(7)], truncated
    np.testing.assert_array_equal(np.asarray(s.time_limit), 3)
    np.testing.assert_array_equal(np.asarray(s.step_count), 1)
    assert c.traces == {"reset": 1, "step": 1}, f"a horizon retraced: {c.traces}"


def test_unknown_task_raises_listing_valid_names():
    with pytest.raises(ValueError) as err:
        make("nope")
    for name in TASK_NAMES:
        assert name in str(err.value)


@pytest.mark.parametrize("name", ["sawyer_push", "sawyer_lift", "sawyer_assembly"])
def test_preset_matches_paper_table(name):
    env = make(name)
    assert env.horizon == 250 and env.dq_step == 0.05 and env.preset.dq_mp == 0.5
    assert abs(env.control_dt - 0.15) < 1e-9
    assert env.n_substeps == 15 and make(name, physics="full").n_substeps == 75  # lean 0.01 s, full 0.002 s

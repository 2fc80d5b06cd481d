"""The compiled device steps (`training.programs`): shared between configs of the same shapes, the reset, and every
system's steps traced on every task."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.envs import TASK_NAMES
from mopa_jax.training import programs
from mopa_jax.training import train
from mopa_jax.training.metrics import Counters
from mopa_jax.training.train_config import ALGORITHMS
from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import TINY


def test_trainers_of_the_same_shapes_share_their_compiled_steps(trainer):
    """A config that differs only in host-side settings reuses the trainer's jitted steps (traced once per
    process); one with other shapes gets its own steps, but the same env and physics step."""
    host_only = ["--seed", "7", "--start-steps", "10", "--eval-episodes", "8", "--planner-workers", "3"]
    other = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", *host_only, "--log-dir", "x"]),
                          planner_pool=False)
    assert other.device_steps is trainer.device_steps
    assert other.device_steps.learn.update is trainer.device_steps.learn.update
    wider = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--update-chunk", "8", "--log-dir", "x"]),
                          planner_pool=False)
    assert wider.device_steps is not trainer.device_steps
    assert wider.device_steps.learn.update is not trainer.device_steps.learn.update
    assert wider.device_steps.env is trainer.device_steps.env
    assert wider.device_steps.advance.step_envs is trainer.device_steps.advance.step_envs
    # Built first by a config whose host-only planner settings differ, the shared steps hold the same Env (a
    # preset's planner workers used to key the Env, so the order of the Trainers decided which one it was).
    assert programs._env_preset(other.config.preset) == programs._env_preset(trainer.config.preset)
    assert other.config.preset != trainer.config.preset
    # ... and the same compiled reset (`rollout.compile_reset`) under its rollout zeros.
    assert wider.device_steps.init_rollout.args[0] is trainer.device_steps.init_rollout.args[0]


def test_init_rollout_is_the_compiled_reset_and_the_rollout_zeros(trainer):
    """`DeviceSteps.init_rollout` splits the key as `rollout.init_rollout` does: the same fresh envs and key."""
    import jax

    from mopa_jax.rollout import init_rollout

    key = jax.random.PRNGKey(5)
    rs = trainer.device_steps.init_rollout(key)
    rs_key, reset_key = jax.random.split(key)
    reset = trainer.device_steps.init_rollout.args[0]
    np.testing.assert_array_equal(rs.key, rs_key)
    np.testing.assert_array_equal(rs.env.obs, reset(jax.random.split(reset_key, 4)).obs)
    assert not np.allclose(rs.env.obs, trainer.device_steps.init_rollout(jax.random.PRNGKey(6)).env.obs)
    ref = jax.eval_shape(lambda k: init_rollout(trainer.device_steps.env, trainer.device_steps.spec, k, 4), key)
    assert jax.tree.structure(rs) == jax.tree.structure(ref)
    assert [(a.shape, a.dtype) for a in jax.tree.leaves(rs)] == [(a.shape, a.dtype) for a in jax.tree.leaves(ref)]
    assert (np.asarray(rs.mode) == 0).all() and (np.asarray(rs.path_len) == 1).all()


@pytest.mark.parametrize("task", [t for t in TASK_NAMES if t != "reach2d"])
def test_every_system_traces_on_every_task(task):
    """Every algorithm's device steps (decide, advance, update) trace with consistent shapes on 2D Push and each
    Sawyer task (reach2d runs every system end to end in this file).

    Shapes only (`jax.eval_shape`, nothing compiles): the end-to-end runs execute them.
    """
    key = jax.random.PRNGKey(0)
    small = ["--env", task, "--num-envs", "2", "--replay-capacity", "64", "--batch-size", "8", "--update-chunk", "2",
             "--start-steps", "8", "--log-dir", "unused"]
    for algo in ALGORITHMS:
        steps = train.Trainer(resolve_config(small + ["--algo", algo]), planner_pool=False).device_steps
        agent = jax.eval_shape(steps.init_agent, key)
        rs = jax.eval_shape(steps.init_rollout, key)
        replay = jax.eval_shape(steps.init_replay)
        stats = jax.eval_shape(lambda: steps.init_stats(Counters(), 8, 1.0))
        # `decide` = sample (per sampling mode; the warm-up flag is data) -> route: the route's shapes follow u's,
        # traced once (under eval_shape a stochastic sample's u would make it trace again: 8 s per IK system).
        for flags in ({}, {"deterministic": True}):
            u = jax.eval_shape(functools.partial(steps.decide.sample_actions, **flags), rs.env.obs, agent.policy_params,
                               key, stats.warmup)
            assert u.shape == (2, steps.spec.action_size) and u.dtype == jnp.float32
        rs2, requests = jax.eval_shape(steps.decide.route, rs, u)
        assert rs2.option_action.shape == (2, steps.spec.action_size)
        assert requests.goal.shape == (2, steps.env.dof)
        target, stepping, q_ref = jax.eval_shape(steps.advance.step_targets, rs)
        assert target.shape == (2, steps.env.dof + steps.env.gripper_dim)
        assert stepping.shape == (2,) and q_ref.shape == (2, steps.env.dof)
        # `step_envs` returns the batch state and the step's results (the same fields, mjx_data dropped).
        env_state, stepped = rs.env, rs.env.replace(mjx_data=None)
        rs3, replay3, stats3, out = jax.eval_shape(steps.advance.finish_and_store, rs, replay, stats, env_state,
                                                   stepped, key)
        assert out.option.action.shape == (2, steps.spec.action_size)
        assert out.reused_mask.shape == (2 * steps.spec.reused_per_path,)
        assert steps.spec.reused_per_path == (steps.spec.reuse_m if steps.spec.mode.uses_planner else 0)
        assert _signature(rs3) == _signature(rs) and _signature(stats3) == _signature(stats)
        rs4, episodes, _, _ = jax.eval_shape(steps.advance.finish_episodes, rs, env_state, stepped, key)
        assert _signature(rs4) == _signature(rs) and episodes.mask.shape == (2,)
        new_agent, stats4 = jax.eval_shape(steps.learn.pay_debt, agent, replay3, stats3, key)
        assert _signature(new_agent) == _signature(agent) and _signature(stats4) == _signature(stats)


def _signature(tree) -> tuple:
    return jax.tree.structure(tree), [(a.shape, a.dtype) for a in jax.tree.leaves(tree)]

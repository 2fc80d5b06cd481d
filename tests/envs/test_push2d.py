"""2D Push task (mopa_jax/envs/push2d.py; clvrai/mopa-rl, env/pusher/pusher_obstacle.py): shapes, reward, reset rule,
physics twins."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mopa_jax.envs import push2d

NAME = "push2d"


# ---- CPU twin of the 2D controller (`push2d.cpu_step` mirrors Push2D._control) ---------------------------
def cpu_step(env, m: mujoco.MjModel, d: mujoco.MjData, target: np.ndarray, integral: np.ndarray) -> np.ndarray:
    """One env step of the CPU twin on model `m`; returns the new integral term."""
    return push2d.cpu_step(env, d, target, integral, model=m)


def cpu_data(env, state, i: int) -> mujoco.MjData:
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = np.asarray(state.mjx_data.qpos[i], np.float64)
    d.qvel[:] = np.asarray(state.mjx_data.qvel[i], np.float64)
    mujoco.mj_kinematics(env.mj_model, d)
    return d


def random_direct_targets(env, q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return q + env.dq_step * rng.uniform(-1.0, 1.0, q.shape)


# ---- batched MJX env ----------------------------------------------------------------------------------
def test_batch_shapes_dtypes_finite(get_compiled):
    c = get_compiled(NAME)
    assert c.batch == 4  # the trainer tests' batch (tests/envs/conftest.py)
    s = c.reset_seed(3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = np.asarray(s.mjx_data.qpos[:, c.env.robot_qpos_ids])
        s = c.step(s, jnp.asarray(random_direct_targets(c.env, q, rng), jnp.float32))
    assert s.obs.shape == (4, 20) and s.obs.dtype == jnp.float32
    assert s.reward.dtype == jnp.float32 and s.done.dtype == jnp.bool_ and s.step_count.dtype == jnp.int32
    assert s.mjx_data.qpos.shape == (4, c.env.mj_model.nq)
    for leaf in jax.tree.leaves(s):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))


def test_determinism(get_compiled):
    c = get_compiled(NAME)
    a, b = c.reset_seed(7), c.reset_seed(7)
    np.testing.assert_array_equal(np.asarray(a.mjx_data.qpos), np.asarray(b.mjx_data.qpos))
    t = a.mjx_data.qpos[:, c.env.robot_qpos_ids] + 0.05
    np.testing.assert_array_equal(np.asarray(c.step(a, t).mjx_data.qpos), np.asarray(c.step(b, t).mjx_data.qpos))



@functools.lru_cache(maxsize=None)
def _pure_reset(env):
    from mopa_jax.rollout import reset_envs

    return jax.jit(functools.partial(reset_envs, env))


def reset_of_each_key(env, keys: np.ndarray):
    """`env.reset(k, horizon)` of each key (the pure reset, vmapped and jitted apart from the trainer's)."""
    return _pure_reset(env.physics_env)(jnp.asarray(keys), jnp.int32(env.horizon))


def test_the_compiled_reset_is_the_reset_of_each_key(get_compiled):
    """`rollout.compile_reset` (the placeholders' auto-reset through the compiled step) gives `env.reset(k)` of
    each key: the new episode's physics, observation, key and time limit, and a fresh state's step fields (no
    reward, no flags, final_obs = obs), with no program of its own beyond its two small ones. Its arrays have the
    types of a stepped state's, weak types included (the pure reset's zero reward terms are weakly typed)."""
    c = get_compiled(NAME)
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(11), c.batch))
    got, want = c.reset(jnp.asarray(keys)), reset_of_each_key(c.env, keys)
    stepped = c.step(got, got.mjx_data.qpos[:, c.env.robot_qpos_ids])
    assert jax.tree.structure(got) == jax.tree.structure(want) == jax.tree.structure(stepped)
    for (path, a), b, s in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want),
                               jax.tree.leaves(stepped)):
        name = jax.tree_util.keystr(path)
        assert (a.shape, a.dtype) == (b.shape, b.dtype), name
        assert (a.shape, a.dtype, a.weak_type) == (s.shape, s.dtype, s.weak_type), name
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(np.asarray(got.key), np.asarray(jax.vmap(jax.random.split)(jnp.asarray(keys)))[:, 0])
    np.testing.assert_array_equal(np.asarray(got.step_count), 0)
    np.testing.assert_array_equal(np.asarray(got.time_limit), c.env.horizon)
    for flag in (got.done, got.truncated, got.success, got.contact_overflow):
        assert not np.asarray(flag).any()
    np.testing.assert_array_equal(np.asarray(got.reward), 0.0)
    np.testing.assert_array_equal(np.asarray(got.final_obs), np.asarray(got.obs))
    assert c.traces == {"reset": 1, "step": 1}, c.traces


def test_autoreset_is_the_step_then_a_reset_with_the_states_key(get_compiled):
    """`autoreset_step` (one kinematics for the stepped and the fresh data) == `step`, then `reset(state.key)`."""
    c = get_compiled(NAME)
    s = c.reset_seed(5)
    t = s.mjx_data.qpos[:, c.env.robot_qpos_ids] + 0.03
    going = c.step(s, t)
    ending = c.step(s.replace(step_count=s.time_limit - 1), t)  # the same step, now at the time limit
    assert not np.asarray(going.done).any() and np.asarray(ending.done).all()
    # The step that was taken: its reward and observation do not depend on the reset.
    np.testing.assert_array_equal(np.asarray(ending.reward), np.asarray(going.reward))
    np.testing.assert_array_equal(np.asarray(ending.final_obs), np.asarray(going.final_obs))
    np.testing.assert_array_equal(np.asarray(going.obs), np.asarray(going.final_obs))
    # The new episode: the reset of the state's key; the next key, ended or not, is the first half of its split
    # (the reset's own).
    keys = np.asarray(jax.vmap(jax.random.split)(s.key))
    fresh = reset_of_each_key(c.env, np.asarray(s.key))
    np.testing.assert_allclose(np.asarray(ending.obs), np.asarray(fresh.obs), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ending.mjx_data.qpos), np.asarray(fresh.mjx_data.qpos), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ending.mjx_data.site_xpos), np.asarray(fresh.mjx_data.site_xpos),
                               atol=1e-6)
    assert not np.allclose(np.asarray(ending.obs), np.asarray(going.obs))
    np.testing.assert_array_equal(np.asarray(ending.step_count), 0)
    np.testing.assert_array_equal(np.asarray(going.step_count), 1)
    np.testing.assert_array_equal(np.asarray(ending.key), np.asarray(keys[:, 0]))
    np.testing.assert_array_equal(np.asarray(going.key), np.asarray(keys[:, 0]))
    assert c.traces == {"reset": 1, "step": 1}, c.traces

def _reward_at(env, box_xy, target_xy, arm_q=(0.0, 0.0, 0.0, 0.0)):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[env.robot_qpos_ids] = arm_q
    d.qpos[list(env.box_qpos)] = box_xy
    d.qpos[list(env.target_qpos)] = target_xy
    mujoco.mj_forward(m, d)
    reward, success, terms = env._reward(mjx.put_data(m, d))
    return float(reward), bool(success), {k: float(v) for k, v in terms.items()}, d


def test_reward_and_success_formula():
    env = push2d.make_push2d()
    # Box on the goal, fingertip far away (arm stretched along +x, fingertip at x ~0.41).
    r, success, terms, d = _reward_at(env, (-0.30, 0.16), (-0.30, 0.16))
    assert success
    d_bg = 0.015  # the original's 3-D distance keeps the box/target height difference
    assert terms["dist_box_goal"] == pytest.approx(d_bg, abs=1e-6)
    assert terms["reach"] == 0.0
    assert r == pytest.approx(150.0 + 0.3 * (1 - np.tanh(5 * d_bg)), abs=1e-4)
    # Box 4.8 cm from the goal in the plane: 3-D distance 0.0503 > 0.05, no success (the original's quirk).
    r, success, terms, _ = _reward_at(env, (-0.30, 0.16), (-0.348, 0.16))
    assert not success and terms["dist_box_goal"] == pytest.approx(np.hypot(0.048, 0.015), abs=1e-5)
    assert r == pytest.approx(0.3 * (1 - np.tanh(5 * terms["dist_box_goal"])), abs=1e-5)
    # Far from both the goal and the fingertip: nothing.
    r, success, terms, _ = _reward_at(env, (-0.30, 0.16), (0.10, -0.10))
    assert (r, success) == (0.0, False)
    # Fingertip next to the box: the reach term, 0.1 (1 - tanh(5 d_eb)).
    tip = d.site_xpos[env.fingertip_site][:2]
    r, success, terms, _ = _reward_at(env, tip + np.array([0.03, 0.0]), (-0.30, 0.16))
    assert terms["dist_fingertip_box"] == pytest.approx(0.03, abs=1e-5)
    assert r == pytest.approx(0.1 * (1 - np.tanh(5 * 0.03)), abs=1e-5)


def test_reset_distribution_matches_original_rule(get_compiled):
    c = get_compiled(NAME)
    env, m = c.env, c.env.mj_model
    d = mujoco.MjData(m)
    boxes, goals = [], []
    for seed in range(64 // c.batch):  # 64 episode starts with the one compiled batch shape
        qpos = np.asarray(c.reset_seed(100 + seed).mjx_data.qpos)
        for q in qpos:
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            assert d.ncon == 0
            box, goal = d.xpos[env.box_body], d.xpos[env.target_body]
            assert np.linalg.norm(box - goal) > 0.1 and goal[0] <= box[0]
            assert np.all(q[list(env.box_qpos)] >= push2d.REGION_LOW - 1e-6)
            assert np.all(q[list(env.box_qpos)] <= push2d.REGION_HIGH + 1e-6)
            assert np.all(np.abs(q[env.robot_qpos_ids]) <= 0.02 + 1e-6)
            boxes.append(box[:2].copy()), goals.append(goal[:2].copy())
    # The rule leaves the box in the right part of the region (x ~ -0.25..-0.24) and the goal in the left part.
    boxes, goals = np.array(boxes), np.array(goals)
    assert np.std(boxes[:, 1]) > 0.01 and np.std(goals, axis=0).min() > 0.005
    assert boxes[:, 0].min() > goals[:, 0].max() - 0.02


def test_mjx_matches_cpu_twin(get_compiled):
    """Same targets from the same state: MJX (float32) and CPU MuJoCo agree after 20 env steps."""
    c = get_compiled(NAME)
    env = c.env
    s = c.reset_seed(11)
    twins = [cpu_data(env, s, i) for i in range(c.batch)]
    integrals = [np.zeros(env.dof) for _ in range(c.batch)]
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = np.asarray(s.mjx_data.qpos[:, env.robot_qpos_ids], np.float64)
        targets = random_direct_targets(env, q, rng)
        s = c.step(s, jnp.asarray(targets, jnp.float32))
        for i, d in enumerate(twins):
            # Feed the CPU twin the MJX-rounded target so both see the same command.
            integrals[i] = cpu_step(env, env.mj_model, d, targets[i].astype(np.float32), integrals[i])
    assert not np.any(np.asarray(s.done))
    q_mjx = np.asarray(s.mjx_data.qpos)
    for i, d in enumerate(twins):
        np.testing.assert_allclose(q_mjx[i, env.robot_qpos_ids], d.qpos[env.robot_qpos_ids], atol=2e-3)
        np.testing.assert_allclose(q_mjx[i, list(env.box_qpos)], d.qpos[list(env.box_qpos)], atol=2e-3)


def test_controller_reaches_target_in_free_space(get_compiled):
    c = get_compiled(NAME)
    env = c.env
    s = c.reset_seed(5)
    q0 = np.asarray(s.mjx_data.qpos[:, env.robot_qpos_ids])
    offset = np.array([0.15, -0.25, 0.2, -0.3])  # stays inside the corridor (checked below)
    target = jnp.asarray(q0 + offset, jnp.float32)
    for _ in range(6):
        s = c.step(s, target)
        assert np.all(np.asarray(s.contact_force) == 0.0)
    np.testing.assert_allclose(np.asarray(s.mjx_data.qpos[:, env.robot_qpos_ids]), np.asarray(target), atol=0.01)


def test_implicitfast_matches_rk4():
    """The full model's implicitfast integrator tracks the original's RK4 over 40 random direct actions."""
    env = push2d.make_push2d(physics="full")
    fast = env.mj_model
    rk4 = mujoco.MjModel.from_xml_string(env.mjcf_xml)
    rk4.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    assert fast.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    rng = np.random.default_rng(0)
    qpos, _ = env._init_qpos_qvel(jax.random.PRNGKey(2))
    da, db = mujoco.MjData(fast), mujoco.MjData(rk4)
    for d, m in ((da, fast), (db, rk4)):
        d.qpos[:] = np.asarray(qpos)
        mujoco.mj_forward(m, d)
    ia, ib = np.zeros(4), np.zeros(4)
    worst_q = worst_box = 0.0
    for _ in range(40):
        target = random_direct_targets(env, da.qpos[env.robot_qpos_ids], rng)
        ia = cpu_step(env, fast, da, target, ia)
        ib = cpu_step(env, rk4, db, target, ib)
        worst_q = max(worst_q, np.abs(da.qpos[env.robot_qpos_ids] - db.qpos[env.robot_qpos_ids]).max())
        worst_box = max(worst_box, np.abs(da.qpos[list(env.box_qpos)] - db.qpos[list(env.box_qpos)]).max())
    assert worst_q < 2e-3 and worst_box < 5e-3, (worst_q, worst_box)

"""The action modes (`mopa_jax.action_modes`): each system's routing, warm-up action, stored H and reuse labels on
small hand-computed arrays (no MJX compile), the algorithm table's modes on push2d, and one `finish_step`."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flax import struct

from mopa_jax import envs, rollout
from mopa_jax.action_modes import split_large as _split_large
from mopa_jax.action_modes import (DISCRETE_SIZE, DirectJoint, DiscreteJoint, EndEffector, LargeJoint,
                                   MopaEndEffector, MopaJoint, Routing, joint_space)
from mopa_jax.action_space import ActionSpace
from mopa_jax.config import TaskPreset
from mopa_jax.ik import IKSpace, make_ik_space
from mopa_jax.envs.base import EnvState
from mopa_jax.rollout import FOLLOW, WAIT, RolloutSpec
from mopa_jax.training.train_config import ALGORITHMS, resolve_config

# A 2-joint arm with one gripper entry and push2d's numbers (dq_step 0.1, dq_mp 1, omega 0.7).
PRESET = TaskPreset(dq_step=0.1, dq_mp=1.0, omega=0.7, reuse_m=4, reward_scale=1.0, horizon=10, total_steps=100)
ENV = SimpleNamespace(dof=2, gripper_dim=1, preset=PRESET, joint_limits=np.array([[-1.0, 1.0], [-0.5, 0.5]]))
SPACE = joint_space(ENV)
LINEAR = joint_space(ENV, linear=True)
# Three envs: e0 at the direct boundary (max |u_j| = omega), e1 beyond it, e2 not acting.
Q = jnp.array([[0.0, 0.0], [0.3, 0.0], [0.2, 0.1]])
U = jnp.array([[0.35, -0.7, 0.3], [0.85, 0.0, -1.0], [1.0, 1.0, 0.5]])
ACTING = jnp.array([True, True, False])
MOPA_GOAL = [[0.05, -0.1], [0.85, 0.0], [1.0, 0.5]]  # q + f(u), f(0.85) = 0.1 + 0.9 * 0.15 / 0.3, clipped
LINEAR_GOAL = [[0.35, -0.5], [1.0, 0.0], [1.0, 0.5]]  # q + u * dq_mp, clipped
SCALED_TARGET = [[0.035, -0.07], [0.385, 0.0], [0.3, 0.2]]  # q + dq_step * u


def _assert_routing(r: Routing, planner, target, goal, gripper):
    np.testing.assert_array_equal(np.asarray(r.planner), planner)
    np.testing.assert_allclose(np.asarray(r.target), target, atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.goal), goal, atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.gripper), gripper, atol=1e-6)


def test_joint_space_is_the_preset_or_its_linear_map():
    assert SPACE == ActionSpace(joint_dim=2, gripper_dim=1, dq_step=0.1, dq_mp=1.0, omega=0.7)
    assert LINEAR == ActionSpace(joint_dim=2, gripper_dim=1, dq_step=0.1, dq_mp=1.0, omega=0.1)


def test_mopa_joint_routes_by_omega_and_steps_f_of_u():
    r = MopaJoint(SPACE).route(ENV, None, U, ACTING, Q)
    _assert_routing(r, [False, True, False], [[0.05, -0.1], [0.4, 0.0], [0.2 + 0.1, 0.1 + 0.1]], MOPA_GOAL,
                    U[:, 2:])
    no_direct = MopaJoint(SPACE, direct=False)
    np.testing.assert_array_equal(np.asarray(no_direct.route(ENV, None, U, ACTING, Q).planner), [True, True, False])
    assert MopaJoint(SPACE).reuse_requires_planner and not no_direct.reuse_requires_planner
    assert MopaJoint(SPACE).uses_planner and MopaJoint(SPACE).action_size == 3


def test_direct_joint_never_plans_and_steps_dq_step_u():
    mode = DirectJoint(SPACE)
    _assert_routing(mode.route(ENV, None, U, ACTING, Q), [False] * 3, SCALED_TARGET, MOPA_GOAL, U[:, 2:])
    assert not mode.uses_planner


@pytest.mark.parametrize("store_h1", [False, True])
def test_large_joint_splits_the_linear_goal_into_direct_sub_steps(store_h1):
    mode = LargeJoint(LINEAR, store_h1=store_h1)
    r = mode.route(ENV, None, U, ACTING, Q)
    _assert_routing(r, [False] * 3, SCALED_TARGET, LINEAR_GOAL, U[:, 2:])
    path = jnp.full((3, 9, 2), 7.0).at[:, 0].set(Q)
    path, path_len = mode.direct_path(path, jnp.array([1, 1, 4]), ACTING & ~r.planner, Q, r.target, r.goal)
    assert path_len.tolist() == [5, 7, 4]  # ceil(0.5 / 0.1), ceil(0.7 / 0.1); e2 keeps its path
    np.testing.assert_allclose(path[0, 1:6], np.arange(1, 6)[:, None] / 5 * np.array([0.35, -0.5]), atol=1e-6)
    np.testing.assert_allclose(path[1, 8], [1.0, 0.0], atol=1e-6)
    np.testing.assert_array_equal(path[2, 1:], 7.0)
    assert mode.stored_steps(jnp.array([3, 0])).tolist() == ([1, 1] if store_h1 else [3, 1])
    assert LargeJoint.max_direct_steps(0.1, 1.0) == 10 and MopaJoint.max_direct_steps(0.1, 1.0) == 1


def test_default_direct_path_is_one_waypoint_and_h_the_executed_steps():
    mode = MopaJoint(SPACE)
    path = jnp.zeros((3, 4, 2))
    target = jnp.arange(6.0).reshape(3, 2)
    new, length = mode.direct_path(path, jnp.array([1, 1, 3]), jnp.array([True, False, True]), Q, target, Q)
    np.testing.assert_array_equal(new[:, 1], [[0, 1], [0, 0], [4, 5]])
    assert length.tolist() == [1, 1, 3] and mode.stored_steps(jnp.array([4, 0])).tolist() == [4, 1]


def test_discrete_joint_routes_by_the_choice():
    mode = DiscreteJoint(LINEAR)
    assert mode.action_size == 3 + DISCRETE_SIZE and mode.discrete_actions == DISCRETE_SIZE
    u = jnp.concatenate([U, jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])], axis=1)
    _assert_routing(mode.route(ENV, None, u, ACTING, Q), [False, True, False], SCALED_TARGET, LINEAR_GOAL, U[:, 2:])
    warm = np.asarray(mode.random_action(jax.random.PRNGKey(0), 64))
    assert warm.shape == (64, 5) and np.abs(warm[:, :3]).max() <= 1.0
    np.testing.assert_array_equal(warm[:, 3:].sum(axis=1), 1.0)
    assert 0 < warm[:, 4].sum() < 64


def test_warm_up_actions_are_uniform_in_the_box():
    for mode in (MopaJoint(SPACE), DirectJoint(SPACE), LargeJoint(LINEAR)):
        u = np.asarray(mode.random_action(jax.random.PRNGKey(1), 32))
        np.testing.assert_array_equal(u, jax.random.uniform(jax.random.PRNGKey(1), (32, 3), minval=-1.0, maxval=1.0))


def test_discrete_reused_segments_are_labelled_planner_actions():
    """k = 1 on every label; kept iff the joint displacement exceeds dq_step (the linear map's omega)."""
    mode = DiscreteJoint(LINEAR)
    waypoints = jnp.array([[0.0, 0.0], [0.05, 0.0], [0.3, 0.0]])
    action, calls_planner = mode.segment_action(ENV, None, jnp.array([0.5]))(waypoints, jnp.array([0, 0]),
                                                                               jnp.array([1, 2]))
    np.testing.assert_allclose(np.asarray(action), [[0.05, 0.0, 0.5, 0.0, 1.0], [0.3, 0.0, 0.5, 0.0, 1.0]], atol=1e-6)
    assert np.asarray(calls_planner).tolist() == [False, True]
    joint, _ = MopaJoint(SPACE).segment_action(ENV, None, jnp.array([0.5]))(waypoints, jnp.array([0]),
                                                                             jnp.array([2]))
    np.testing.assert_allclose(np.asarray(joint), [[0.7 + 0.3 * 0.2 / 0.9, 0.0, 0.5]], atol=1e-6)  # f^-1(0.3)


@pytest.mark.parametrize("planner, direct, expected", [(False, True, [False] * 3), (True, True, [False, True, False]),
                                                      (True, False, [True, True, False])])
def test_end_effector_routes_the_ik_target(planner, direct, expected):
    ik = IKSpace(pos_dims=2, rot_dims=0, gripper_dim=1, action_range=0.1, box_lo=(-1.0, -1.0), box_hi=(1.0, 1.0))
    mode = (MopaEndEffector if planner else EndEffector)(SPACE, ik=ik, direct=direct)
    q_ik = Q + jnp.array([[0.05, -0.1], [0.5, 0.0], [2.0, 0.0]])  # e0 within dq_step, e1 beyond, e2 not acting
    r = mode.route_target(ENV, q_ik, U, ACTING, Q)
    _assert_routing(r, expected, [[0.05, -0.1], [0.4, 0.0], [0.3, 0.1]], [[0.05, -0.1], [0.8, 0.0], [1.0, 0.1]],
                    U[:, 2:])
    assert mode.action_size == 3 and mode.uses_planner == planner and mode.reuse_requires_planner == direct


@pytest.fixture(scope="module")
def push2d():
    return envs.make("push2d")


def test_algorithms_build_their_modes_on_push2d(push2d):
    """The table's mode of every `--algo` (no MJX compile: building a mode reads the preset and the model)."""
    space = ActionSpace(joint_dim=4, gripper_dim=0, dq_step=0.1, dq_mp=1.0, omega=0.7)
    linear = ActionSpace(joint_dim=4, gripper_dim=0, dq_step=0.1, dq_mp=1.0, omega=0.1)
    expected = {
        "mopa_sac": MopaJoint(space), "mopa_td3": MopaJoint(space), "sac": DirectJoint(space),
        "sac_large": LargeJoint(linear), "mopa_sac_discrete": DiscreteJoint(linear),
        "sac_ik": EndEffector(space, ik=make_ik_space(push2d, 0.01, rot_weight=2.0)),
        "mopa_sac_ik": MopaEndEffector(space, ik=make_ik_space(push2d, 0.1, rot_weight=1.0)),
    }
    assert set(expected) == set(ALGORITHMS)
    for algo, mode in expected.items():
        config = resolve_config(["--env", "push2d", "--algo", algo])
        built = ALGORITHMS[algo].mode.build(push2d, config.mode_options)
        assert built == mode and hash(built) == hash(mode), algo
        # The MoPA systems plan (a pool runs, reuse applies), the SAC baselines never; the built mode answers.
        assert built.uses_planner == algo.startswith("mopa_"), algo
        # The baselines' scripts: reward scale 10 and deterministic evaluation; MoPA-SAC: the task's scale,
        # stochastic evaluation; MoPA-TD3 evaluates its deterministic policy.
        table = ALGORITHMS[algo]
        assert config.sac.reward_scale == (0.2 if algo.startswith("mopa_") else 10.0), algo
        assert table.eval_deterministic == (not algo.startswith("mopa_") or algo == "mopa_td3"), algo
    assert MopaJoint.build(push2d, resolve_config(["--no-direct"]).mode_options) == MopaJoint(space, direct=False)
    h1 = resolve_config(["--algo", "sac_large", "--sac-large-h1"])
    assert LargeJoint.build(push2d, h1.mode_options) == LargeJoint(linear, store_h1=True)
    with pytest.raises(TypeError):  # the table is closed
        ALGORITHMS["ppo"] = ALGORITHMS["sac"]


@struct.dataclass
class _Data:
    qpos: jax.Array


def _env_states(env, qpos: np.ndarray, obs: jax.Array, reward=0.0, done=False) -> EnvState:
    """A batch of `EnvState`s holding only what the collector reads (no MJX data: `qpos` alone)."""
    n = qpos.shape[0]
    return EnvState(mjx_data=_Data(jnp.asarray(qpos, jnp.float32)), obs=obs, final_obs=obs,
                    reward=jnp.full((n,), reward, jnp.float32), done=jnp.full((n,), done), truncated=jnp.zeros(n, bool),
                    success=jnp.full((n,), done), step_count=jnp.zeros(n, jnp.int32),
                    time_limit=jnp.full((n,), env.horizon, jnp.int32), contact_force=jnp.zeros(n),
                    contact_overflow=jnp.zeros(n, bool), ctrl_state=jnp.zeros((n, env.dof)), reward_terms={},
                    key=jnp.zeros((n, 2), jnp.uint32))


@pytest.mark.parametrize("mode_name", ["discrete", "large_h1"])
def test_route_and_finish_step_on_push2d(push2d, mode_name, monkeypatch):
    """One decision routed and its option finished on push2d (`route_decisions` -> a fake physics step ->
    `finish_step`, unjitted and without MJX data: nothing compiles): a discrete planner option's reused segments
    carry k = 1; SAC Large with `store_h1` stores H = 1 for its multi-step option."""
    env = push2d
    space = ActionSpace(joint_dim=4, gripper_dim=0, dq_step=0.1, dq_mp=1.0, omega=0.1)
    mode = DiscreteJoint(space) if mode_name == "discrete" else LargeJoint(space, store_h1=True)
    spec = RolloutSpec(mode=mode, gamma=0.5, max_path_len=8, reuse_m=4 if mode.uses_planner else 0)
    qpos = np.zeros((2, env.mj_model.nq), np.float32)
    obs = jnp.zeros((2, env.obs_size), jnp.float32)
    monkeypatch.setattr(rollout, "batch_reset", lambda env, key, n: _env_states(env, qpos, obs))
    rs = rollout.init_rollout(env, spec, jax.random.PRNGKey(0), 2)
    joint_u = jnp.array([[0.05, 0.0, 0.0, 0.0], [0.6, 0.0, 0.0, 0.0]])
    u = jnp.concatenate([joint_u, jnp.array([[1.0, 0.0], [0.0, 1.0]])], axis=1) if mode_name == "discrete" else joint_u
    rs, requests = rollout.route_decisions(env, spec, rs, u)
    if mode_name == "discrete":
        assert np.asarray(rs.mode).tolist() == [FOLLOW, WAIT] and np.asarray(requests.mask).tolist() == [False, True]
        np.testing.assert_allclose(np.asarray(requests.goal[1]), [0.6, 0, 0, 0], atol=1e-6)
        np.testing.assert_allclose(np.asarray(rs.path[0, 1]), [0.005, 0, 0, 0], atol=1e-6)  # dq_step * u
        # The planner's path for env 1: 6 waypoints of 0.1 rad.
        path = np.asarray(rs.path).copy()
        path[1, 1:7] = np.arange(1, 7)[:, None] * np.array([0.1, 0, 0, 0])
        rs = rs.replace(mode=jnp.full((2,), FOLLOW), path=jnp.asarray(path), path_len=jnp.array([1, 6]))
    else:
        assert np.asarray(rs.mode).tolist() == [FOLLOW, FOLLOW] and not np.asarray(requests.mask).any()
        assert np.asarray(rs.path_len).tolist() == [1, 6]  # ceil(0.05 / 0.1), ceil(0.6 / 0.1) sub-steps
        np.testing.assert_allclose(np.asarray(rs.path[1, 1:7, 0]), 0.1 * np.arange(1, 7), atol=1e-6)
    for k in range(6):
        stepped = _env_states(env, qpos, obs + (k + 1), reward=1.0)
        rs, out = rollout.finish_step(env, spec, rs, stepped, stepped, jax.random.PRNGKey(k))
        if k == 0:
            assert np.asarray(out.option_mask).tolist() == [True, False] and float(out.option.steps[0]) == 1.0
    assert np.asarray(out.option_mask).tolist() == [False, True]
    assert float(out.option.reward[1]) == pytest.approx(sum(0.5 ** i for i in range(6)))
    np.testing.assert_allclose(np.asarray(out.option.action[1]), np.asarray(u[1]))
    if mode_name == "discrete":
        assert float(out.option.steps[1]) == 6.0
        mask = np.asarray(out.reused_mask).reshape(2, 4)
        assert not mask[0].any() and mask[1].any()
        labels = np.asarray(out.reused.action).reshape(2, 4, 6)[1][mask[1]]
        np.testing.assert_array_equal(labels[:, 4:], np.broadcast_to([0.0, 1.0], (len(labels), 2)))
        h = np.asarray(out.reused.steps).reshape(2, 4)[1][mask[1]]
        np.testing.assert_allclose(labels[:, 0], 0.1 * h, atol=1e-5)  # f^-1 of the linear map: u = dq / dq_mp
    else:
        assert float(out.option.steps[1]) == 1.0  # the original's H = 1 quirk
        assert out.reused_mask.shape == (0,)


def test_split_large_makes_equal_sub_steps_of_at_most_dq_step():
    q = jnp.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    goal = jnp.array([[0.25, -0.1], [1.0, 1.0], [0.05, 0.0]])
    path = jnp.full((3, 9, 2), 7.0).at[:, 0].set(q)
    acting = jnp.array([True, True, False])
    new, length = _split_large(path, jnp.array([5, 5, 5]), acting, q, goal, dq_step=0.1)
    assert length.tolist() == [3, 1, 5]  # ceil(0.25 / 0.1) = 3; a zero move still takes one step
    np.testing.assert_allclose(new[0, 1:4], [[0.25 / 3, -0.1 / 3], [0.5 / 3, -0.2 / 3], [0.25, -0.1]], atol=1e-6)
    np.testing.assert_allclose(new[0, 4:], np.broadcast_to([0.25, -0.1], (5, 2)), atol=1e-6)
    assert np.abs(np.diff(np.asarray(new[0, :4]), axis=0)).max() <= 0.1 + 1e-6
    np.testing.assert_allclose(new[1, 1], [1.0, 1.0])
    np.testing.assert_array_equal(new[2, 1:], path[2, 1:])  # envs not acting keep their path

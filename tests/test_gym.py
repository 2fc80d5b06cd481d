"""Gymnasium front ends (mopa_jax/gym.py): the checker, the CPU twin's numbers, planner routing, vector env."""

from __future__ import annotations

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from mujoco import mjx

from mopa_jax.envs import TASK_NAMES
from mopa_jax.gym import GYM_IDS, MopaEnv, MopaVectorEnv, joint_mode, make_gym
from mopa_jax.parallel import make_mesh
from mopa_jax.rollout import FOLLOW, RolloutSpec, compile_reset, rollout_of, step_targets
from mopa_jax.envs.render import RenderUnavailable, render

pytestmark = pytest.mark.filterwarnings("ignore:.*Box observation space (minimum|maximum) value is:UserWarning")


def _gl_available() -> bool:
    from mopa_jax.envs import make

    try:
        render(make("push2d"), make("push2d").mj_model.qpos0, width=16, height=16)
        return True
    except RenderUnavailable:
        return False


GL = _gl_available()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_check_env_passes(name):
    env = make_gym(name, render_mode="rgb_array" if GL else None)
    check_env(env.unwrapped, skip_render_check=not GL)
    assert env.observation_space.shape == (env.unwrapped.task.obs_size,)
    assert env.action_space.shape == (env.unwrapped.task.action_size,)
    if GL:
        env.reset(seed=0)
        frame = env.render()
        assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8 and frame.std() > 5.0
    env.close()


def test_registered_ids_and_errors():
    assert set(GYM_IDS) == set(TASK_NAMES)
    env = gymnasium.make("mopa_jax/SawyerAssembly-v0", horizon=7)
    assert env.unwrapped.task.name == "sawyer_assembly" and env.unwrapped.task.horizon == 7
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        make_gym("nope")
    with pytest.raises(ValueError, match="unknown render_mode"):
        MopaEnv("push2d", render_mode="human")


@pytest.mark.parametrize("name", TASK_NAMES)
def test_cpu_twin_obs_and_reward_equal_the_task_functions(name):
    """The fields copied from MjData give the same obs/reward as a full `mjx.put_data` (nothing read is missing)."""
    env = MopaEnv(name)
    obs, _ = env.reset(seed=3)
    env.action_space.seed(3)
    for _ in range(4):
        obs, reward, _, _, _ = env.step(env.action_space.sample())
        data = mjx.put_data(env.task.mj_model, env.data)
        ref_reward, _, _ = env.task._reward(data)
        np.testing.assert_allclose(obs, np.asarray(env.task._observe(data)), atol=1e-5)
        np.testing.assert_allclose(reward, float(ref_reward), atol=1e-5)


def test_cpu_twin_keeps_every_contact_beyond_the_mjx_slots():
    """A CPU state with more contacts than the MJX model has slots is padded to the next power of two, not cut."""
    from types import SimpleNamespace

    from mopa_jax.envs import make
    from mopa_jax.envs.twin import MIRRORED, contact_slots, mirror

    env = make("push2d")
    slots = contact_slots(env)
    d = mujoco.MjData(env.mj_model)
    n = slots + 3
    fake = SimpleNamespace(**{k: getattr(d, k) for k in MIRRORED}, ncon=n, contact=SimpleNamespace(
        geom=np.arange(2 * n).reshape(n, 2), dist=-np.ones(n), includemargin=np.zeros(n)))
    _, geom, dist, margin = mirror(env, fake)
    rows = 1 << (n - 1).bit_length()
    assert geom.shape == (rows, 2) and dist.shape == margin.shape == (rows,) and rows >= n
    np.testing.assert_array_equal(geom[:n], fake.contact.geom)
    assert np.all(dist[:n] == -1.0) and np.all(dist[n:] == 1e9)  # padding rows never touch
    fake.ncon = 2
    assert mirror(env, fake)[2].shape == (slots,)  # within the slots: the MJX model's shape


def test_scripted_lift_succeeds_through_the_gym_env():
    """Replaying the scripted Sawyer Lift solution: same rewards as `scripted.run_cpu`, grasp (contacts) included."""
    from mopa_jax.envs import scripted
    from mopa_jax.envs.sawyer import cpu_reset

    env = MopaEnv("sawyer_lift")
    env.reset(seed=0)
    qpos = cpu_reset(env.task).qpos.copy()
    targets, _ = scripted.scripted_solution(env.task, qpos)
    _, log = scripted.run_cpu(env.task, qpos, targets)
    mujoco.mj_resetData(env.task.mj_model, env.data)
    env.data.qpos[:] = qpos
    mujoco.mj_forward(env.task.mj_model, env.data)  # as `cpu_reset` (and `MopaEnv.reset`)
    rewards = []
    for target in targets[: len(log)]:
        _, reward, terminated, truncated, info = env.step_target(target)
        rewards.append(reward)
    assert terminated and not truncated and info["grasped"] == 1.0 and info["is_success"]
    np.testing.assert_allclose(rewards, [entry["reward"] for entry in log], atol=1e-5)


def test_time_limit_truncates():
    env = MopaEnv("push2d", horizon=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(4, np.float32))[3] for _ in range(3)]
    assert flags == [False, False, True]


# Checking the wrapper is the point of this test.
@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version:UserWarning")
def test_planner_wrapper_routes_large_actions_and_passes_the_checker():
    env = make_gym("push2d", use_planner=True)
    env.reset(seed=1)
    q0 = env.unwrapped.data.qpos[:4].copy()
    _, _, _, _, info = env.step(np.full(4, 0.95, np.float32))  # |u| > omega: a 0.97 rad goal on every joint
    assert info["planner"] and info["plan_status"] in ("interpolated", "planned", "goal_adjusted", "failed")
    if info["plan_status"] != "failed":
        assert info["option_steps"] > 1
        moved = np.abs(env.unwrapped.data.qpos[:4] - q0).max()
        assert moved > env.unwrapped.task.dq_step  # more than one direct step could do
    _, _, _, _, info = env.step(np.full(4, 0.1, np.float32))  # small: direct
    assert not info["planner"] and info["option_steps"] == 1
    check_env(env, skip_render_check=True)


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version:UserWarning")
def test_planner_wrapper_follows_a_plan_with_the_collectors_targets(monkeypatch):
    """Along a planned path the wrapper sends, step by step, the collector's own (target, q_ref): those of
    `rollout.step_targets` for the same path, measured joints and previous desired joints, bit for bit."""
    from mopa_jax.planner import MotionPlanner

    task = MopaEnv("push2d").task
    # A generous RRT time limit: on a loaded CPU the 1 s default can run out and fail the plan.
    env = make_gym("push2d", use_planner=True, planner_kwargs={"planner": MotionPlanner(task.planner_spec(),
                                                                                       time_limit=30.0)})
    base, planner = env.unwrapped, env.planner
    env.reset(seed=1)
    plans, sent = [], []
    plan, step_target = planner.plan, base.step_target
    monkeypatch.setattr(planner, "plan", lambda *a, **k: plans.append(plan(*a, **k)) or plans[-1])

    def recording_step_target(target, q_ref=None):  # the real step, recording what it was sent
        sent.append((base.data.qpos.copy(), np.array(target), np.array(q_ref)))
        return step_target(target, q_ref)

    monkeypatch.setattr(base, "step_target", recording_step_target)
    _, _, _, _, info = env.step(np.full(4, -0.95, np.float32))  # |u| > omega: an RRT plan of ~100 waypoints
    assert info["planner"] and info["plan_status"] != "failed" and info["option_steps"] == len(sent) > 3
    path = np.asarray(plans[0].path, np.float32)  # (n, dof), the start first
    assert len(path) == len(sent) + 1
    moved = np.abs(sent[-1][0][:4] - sent[0][0][:4]).max()
    assert moved > base.task.dq_step, "the arm followed the path"

    assert base.task is task
    spec = RolloutSpec(mode=joint_mode(task), max_path_len=len(path) - 1)
    rs = rollout_of(task, spec, compile_reset(task, make_mesh(1))(jax.random.split(jax.random.PRNGKey(0), 4)),
                    jax.random.PRNGKey(1))
    n = rs.mode.shape[0]
    rs = rs.replace(mode=jnp.full(n, FOLLOW, jnp.int32), path=jnp.broadcast_to(path, rs.path.shape),
                    path_len=jnp.full(n, len(path) - 1, jnp.int32), from_planner=jnp.ones(n, bool))
    q_des = None
    for k, (qpos, target, q_ref) in enumerate(sent):
        measured = jnp.broadcast_to(jnp.asarray(qpos, jnp.float32), rs.env.mjx_data.qpos.shape)
        data = rs.env.mjx_data.replace(qpos=measured)
        rs = rs.replace(env=rs.env.replace(mjx_data=data), path_pos=jnp.full(n, k, jnp.int32),
                        q_des=rs.q_des if q_des is None else jnp.broadcast_to(q_des, rs.q_des.shape))
        want_target, stepping, want_q_ref = jax.device_get(step_targets(task, spec, rs))
        assert stepping.all()
        np.testing.assert_array_equal(target, want_target[0], err_msg=f"target of waypoint {k + 1}")
        np.testing.assert_array_equal(q_ref, want_q_ref[0], err_msg=f"controller reference of waypoint {k + 1}")
        q_des = want_target[0, :task.dof]  # the collector carries its desired joints over (`finish_step`)


def test_vector_env_steps_a_batch_of_4_with_auto_reset():
    # The physics step is the trainer tests' program (batch 4, horizon 60: tests/envs/conftest.py), served by the
    # compilation cache; gymnasium.make_vec reaches the same cached jit.
    horizon = 60
    venv = gymnasium.make_vec("mopa_jax/Push2D-v0", num_envs=4, vectorization_mode="vector_entry_point",
                              horizon=horizon)
    assert isinstance(venv, MopaVectorEnv) and venv.num_envs == 4
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (4, 20) and obs.dtype == np.float32
    venv.action_space.seed(0)
    for t in range(horizon):
        actions = venv.action_space.sample()
        assert actions.shape == (4, 4)
        obs, reward, terminated, truncated, info = venv.step(actions)
        assert obs.shape == (4, 20) and reward.shape == (4,) and np.isfinite(obs).all()
    ended = terminated | truncated
    assert ended.all(), "every env reaches the horizon"
    assert info["_final_obs"].all() and np.stack(info["final_obs"]).shape == (4, 20)
    assert np.asarray(venv.state.step_count).tolist() == [0, 0, 0, 0], "auto-reset started new episodes"
    # After the reset the new episodes' observations are returned, not the final ones.
    assert not np.allclose(obs, np.stack(info["final_obs"]))
    obs, _, terminated, truncated, info = venv.step(venv.action_space.sample())
    assert not (terminated | truncated).any() and "final_obs" not in info
    assert np.asarray(venv.state.step_count).tolist() == [1, 1, 1, 1]
    venv.close()

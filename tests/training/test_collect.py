"""One collector iteration (`training.collect`) on reach2d and Sawyer Lift (real MJX): planned paths, their
transitions and reused segments, holds, failed and too-long plans, truncation, contact budget overflows."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import replay as replay_lib
from mopa_jax.training import collect
from mopa_jax.training import train
from mopa_jax.training.metrics import Counters
from mopa_jax.training.planner_link import TRAIN_ID_OFFSET, Lane, pack_plans
from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import SAWYER_TINY, TINY


def fresh_stats(trainer, transitions: int = 0):
    """The device `RunStats` of a run that has stored `transitions` (warm-up of 0 steps, one update each)."""
    return trainer.device_steps.init_stats(Counters(transitions=transitions), 0, 1.0)


def advance(trainer, rs, replay, key):
    """Training's advance (`collect.advance_and_store`) from fresh statistics: (rs, replay, step output)."""
    rs, replay, _, out = collect.advance_and_store(trainer.device_steps, rs, replay, fresh_stats(trainer), key)
    return rs, replay, out


def _env0(tree):
    """Env 0's slice of a batched pytree (e.g. its MJX data)."""
    import jax

    return jax.tree.map(lambda x: x[0], tree)


def _joints(obs):
    """reach2d's joint angles (4,) from an observation (cos q, sin q first)."""
    import numpy as np

    obs = np.asarray(obs)
    return np.arctan2(obs[4:8], obs[0:4])


def test_a_planned_path_becomes_one_smdp_transition_plus_reused_segments(trainer):
    """Install a 6-waypoint path by hand and check the stored option and reused segments against the env's
    own per-step rewards and observations (`env._reward` / `env._observe` on the env's state after each step)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.action_space import inverse_rescale_action
    from mopa_jax.rollout import FOLLOW, WAIT

    env, gamma = trainer.device_steps.env, trainer.device_steps.spec.gamma
    key = jax.random.PRNGKey(3)
    rs = trainer.device_steps.init_rollout(key)
    params = trainer.device_steps.networks.init_policy(key)
    # Force env 0 to the planner branch with a large action, the others direct.
    rs, req = collect.decide(trainer.device_steps, rs, params, key, random_actions=True)
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True),
                    option_action=rs.option_action.at[0].set(jnp.full((4,), 0.9)))
    q0 = np.asarray(rs.path[0, 0])
    n_way = 6
    path = np.zeros((4, trainer.device_steps.spec.max_path_len + 1, 4), np.float32)
    path[0, : n_way + 1] = q0 + np.linspace(0, 1, n_way + 1)[:, None] * np.array([0.0, 0.0, 0.0, 0.5])
    rs = trainer.device_steps.decide.receive(rs, jnp.array([0, 4, 4, 4]), jnp.asarray(path),
                                             jnp.array([n_way, 1, 1, 1]))
    assert int(rs.mode[0]) == FOLLOW
    replay = replay_lib.init(trainer.device_steps.buffer)
    outs, own_rewards, own_obs = [], [], [np.asarray(rs.env.obs[0])]
    for k in range(n_way):
        rs, replay, out = advance(trainer, rs, replay, jax.random.fold_in(key, k))
        outs.append(out)
        data = _env0(rs.env.mjx_data)  # no episode ends in these 6 steps: the state after the step
        own_rewards.append(float(env._reward(data)[0]))
        own_obs.append(np.asarray(env._observe(data)))
    assert all(not bool(o.option_mask[0]) for o in outs[:-1])
    last = outs[-1]
    assert bool(last.option_mask[0])
    assert float(last.option.steps[0]) == n_way
    expected = sum(gamma ** k * r for k, r in enumerate(own_rewards))
    np.testing.assert_allclose(float(last.option.reward[0]), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(last.option.next_obs[0]), own_obs[-1], atol=1e-6)
    assert float(last.option.done[0]) == 0.0 and not bool(last.episodes.mask[0])
    np.testing.assert_allclose(np.asarray(last.option.action[0]), 0.9)
    # The original's plan following (q_des carries over, rollout.plan_follow_target): the wrist ends within
    # 0.01 rad of the path's end after 6 steps of 0.083 rad (reach2d's servo does ~87% of a step in one env step).
    np.testing.assert_allclose(_joints(own_obs[-1]), path[0, n_way], atol=0.01)
    # Reused sub-segments come only from env 0 (the planner path), each with 1 <= H <= 6.
    m = trainer.device_steps.spec.reused_per_path
    mask = np.asarray(last.reused_mask).reshape(4, m)
    assert mask[0].any() and not mask[1:].any()
    reused = jax.tree.map(lambda x: np.asarray(x).reshape((4, m) + x.shape[1:])[0][mask[0]], last.reused)
    for obs, next_obs, action, reward, steps in zip(reused.obs, reused.next_obs, reused.action, reused.reward,
                                                    reused.steps):
        # Segment (n, k): its observations are the env's after n and k waypoints.
        n = next(i for i, o in enumerate(own_obs) if np.array_equal(o, obs))
        k = next(i for i, o in enumerate(own_obs) if np.array_equal(o, next_obs))
        assert 0 <= n < k <= n_way and steps == k - n
        np.testing.assert_allclose(_joints(obs), path[0, n], atol=0.01)  # the arm was at waypoint n
        np.testing.assert_allclose(reward, sum(gamma ** (i - n) * own_rewards[i] for i in range(n, k)), rtol=1e-5)
        np.testing.assert_allclose(action, inverse_rescale_action(path[0, k] - path[0, n],
                                                                  trainer.device_steps.spec.space), atol=1e-5)
    # The replay holds what the steps stored (`advance` stores into the replay it is given; each call counted
    # its own transitions from fresh statistics): every option and reused segment of the 6 steps.
    assert int(replay.size) == sum(int(np.sum(o.option_mask)) + int(np.sum(o.reused_mask)) for o in outs) > 0


def placed_like_the_trainer(trainer, rs):
    """`rs` with the trainer's rollout shardings: a hand-edited state must not make the jitted steps compile
    again for other input shardings (the physics step is the costly one)."""
    import jax

    ref = trainer.device_steps.init_rollout(jax.random.PRNGKey(0))
    return jax.device_put(rs, jax.tree.map(lambda x: x.sharding, ref))


def _all_holding(trainer, rs, step_count=None):
    """Every env about to execute a one-waypoint direct hold of its joints (optionally at `step_count`)."""
    import jax.numpy as jnp

    from mopa_jax.rollout import FOLLOW

    n = rs.mode.shape[0]
    q = rs.env.mjx_data.qpos[:, trainer.device_steps.env.robot_qpos_ids]
    env = rs.env if step_count is None else rs.env.replace(step_count=jnp.full((n,), step_count, jnp.int32))
    rs = rs.replace(env=env, mode=jnp.full((n,), FOLLOW, jnp.int32), path=rs.path.at[:, 0].set(q).at[:, 1].set(q),
                    path_len=jnp.ones((n,), jnp.int32), path_pos=jnp.zeros((n,), jnp.int32),
                    from_planner=jnp.zeros((n,), bool), option_obs=rs.env.obs,
                    option_action=jnp.zeros_like(rs.option_action))
    return placed_like_the_trainer(trainer, rs)


def test_contact_budget_overflows_are_counted_for_stepping_envs_only(trainer):
    """`StepOutput.contact_overflow` (the metrics column `contact_overflow_steps`) counts the stepping envs
    whose step reported a full contact budget (`EnvState.contact_overflow`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.rollout import WAIT

    key = jax.random.PRNGKey(6)
    rs = _all_holding(trainer, trainer.device_steps.init_rollout(key))
    rs = placed_like_the_trainer(trainer, rs.replace(mode=rs.mode.at[3].set(WAIT)))  # env 3 waits for a plan
    target, stepping, q_ref = trainer.device_steps.advance.step_targets(rs)
    assert np.asarray(stepping).tolist() == [True, True, True, False]
    env_state, stepped = trainer.device_steps.advance.step_envs(rs.env, target, stepping, q_ref)
    stepped = stepped.replace(contact_overflow=jnp.array([True, False, True, True]))
    _, _, stats, out = trainer.device_steps.advance.finish_and_store(rs, replay_lib.init(trainer.device_steps.buffer),
                                                                     fresh_stats(trainer), env_state, stepped, key)
    assert int(out.contact_overflow) == 2
    # ... and the device statistics count them with the step's env steps.
    assert int(stats.contact_overflow_steps) == 2 and int(stats.env_steps) == 3


def test_time_limit_truncation_bootstraps_unless_timeout_terminal(trainer):
    """An option that ends at the horizon is stored with done = 0 (bootstrapped); `--timeout-terminal` stores
    done = 1 (the original's quirk)."""
    import dataclasses
    import functools

    import jax
    import numpy as np

    from mopa_jax.agents.sac import smdp_target
    from mopa_jax.rollout import finish_step

    key = jax.random.PRNGKey(5)
    rs = _all_holding(trainer, trainer.device_steps.init_rollout(key), step_count=trainer.device_steps.env.horizon - 1)
    target, stepping, q_ref = trainer.device_steps.advance.step_targets(rs)
    env_state, stepped = trainer.device_steps.advance.step_envs(rs.env, target, stepping, q_ref)
    assert np.all(np.asarray(stepped.done)) and np.all(np.asarray(stepped.truncated))
    assert not np.any(np.asarray(stepped.success))
    _, _, _, out = trainer.device_steps.advance.finish_and_store(rs, replay_lib.init(trainer.device_steps.buffer),
                                                                 fresh_stats(trainer), env_state, stepped, key)
    assert np.all(np.asarray(out.option_mask)) and np.all(np.asarray(out.episodes.mask))
    np.testing.assert_array_equal(np.asarray(out.option.done), 0.0)
    np.testing.assert_array_equal(np.asarray(out.option.steps), 1.0)
    np.testing.assert_allclose(np.asarray(out.option.next_obs), np.asarray(stepped.final_obs))
    # Bootstrapped: the SAC target keeps gamma^H (min Q' - alpha log pi') (here min Q' - ... = 2).
    y = smdp_target(out.option.reward, out.option.done, out.option.steps, 2.0, 0.0, 1.0, 0.99, 0.5)
    np.testing.assert_allclose(np.asarray(y), 0.5 * np.asarray(out.option.reward) + 0.99 * 2.0, rtol=1e-6)

    terminal = train.Trainer(resolve_config(TINY + ["--timeout-terminal", "--log-dir", "unused"]), planner_pool=False)
    assert terminal.device_steps.spec.timeout_terminal
    # The same bookkeeping with the flag (reuse off: a smaller program to compile; no planner path here).
    spec = dataclasses.replace(trainer.device_steps.spec, timeout_terminal=terminal.device_steps.spec.timeout_terminal,
                               reuse_m=0)
    _, out_t = jax.jit(functools.partial(finish_step, trainer.device_steps.env, spec))(rs, env_state, stepped, key)
    np.testing.assert_array_equal(np.asarray(out_t.option.done), 1.0)
    np.testing.assert_allclose(np.asarray(out_t.option.reward), np.asarray(out.option.reward))


def test_failed_and_too_long_plans_through_the_delivery_path(trainer):
    """A failed plan (a real planner answer) and a plan longer than the path buffer, delivered by the
    trainer's `PlannerLink.deliver`: the failure is stored as one H = 1 transition of the policy's u that held
    the arm, with the env's own reward; the long plan runs (the buffer is the horizon: the time limit would end
    it first) and is counted. With a buffer shorter than the horizon it fails instead (`pack_plans`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.planner import MotionPlanner
    from mopa_jax.planner.planner import PlanResult, PlanStatus
    from mopa_jax.rollout import FOLLOW, WAIT

    env = trainer.device_steps.env
    key = jax.random.PRNGKey(8)
    rs = trainer.device_steps.init_rollout(key)
    u = jnp.array([[0.95, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -0.9]] + [[0.0] * 4] * 2)
    rs = _all_holding(trainer, rs).replace(
        mode=jnp.array([WAIT, WAIT, FOLLOW, FOLLOW]), from_planner=jnp.array([True, True, False, False]),
        option_action=u)
    qpos = np.asarray(rs.env.mjx_data.qpos, np.float64)
    q = qpos[:, env.robot_qpos_ids]
    # Env 0: joint0 +0.4 rad puts the stretched arm through the wall; the naive planner fails that goal.
    failed = MotionPlanner(env.planner_spec(), invalid_target="naive").plan(qpos[0], q[0] + [0.4, 0, 0, 0])
    assert failed.status is PlanStatus.FAILED
    # Env 1: a (made-up) plan of more waypoints than the buffer (= the 60-step horizon) holds.
    length = trainer.device_steps.spec.max_path_len
    assert length == env.horizon == 60
    long_path = q[1] + np.linspace(0.0, 1.0, length + 3)[:, None] * np.array([0.0, 0.0, 0.0, -0.3])
    too_long = PlanResult(path=long_path, status=PlanStatus.PLANNED, goal=long_path[-1])
    waiting = {(0, -1), (1, -2)}
    trainer.link.stash.update({(0, -1): failed, (1, -2): too_long})
    counters = Counters()
    rs = trainer.link.deliver(Lane(TRAIN_ID_OFFSET, waiting), rs, counters, block=False)
    assert not waiting and not trainer.link.stash
    assert counters.plan_status == {"failed": 1, "planned": 1} and counters.plans_too_long == 1
    assert np.asarray(rs.mode).tolist() == [FOLLOW] * 4 and np.asarray(rs.path_len).tolist() == [1, length, 1, 1]
    np.testing.assert_allclose(np.asarray(rs.path[1]), long_path[: length + 1], atol=1e-6)
    rs1, _, out = advance(trainer, rs, replay_lib.init(trainer.device_steps.buffer), key)
    assert np.asarray(out.option_mask).tolist() == [True, False, True, True]
    assert not np.any(np.asarray(out.reused_mask))
    assert float(out.option.steps[0]) == 1.0 and int(out.stored_planner) == 1
    np.testing.assert_allclose(np.asarray(out.option.action[0]), np.asarray(u[0]))
    data = jax.tree.map(lambda x: x[0], rs1.env.mjx_data)
    np.testing.assert_allclose(float(out.option.reward[0]), float(env._reward(data)[0]), rtol=1e-6)
    # The hold: the arm stays where it was (it starts at rest).
    np.testing.assert_allclose(np.asarray(data.qpos)[env.robot_qpos_ids], q[0], atol=0.01)
    np.testing.assert_allclose(np.asarray(out.option.next_obs[0]), np.asarray(env._observe(data)), atol=1e-6)
    assert float(out.option.done[0]) == 0.0

    # A buffer of 8 waypoints in 60-step episodes would cut the plan inside the episode: it fails (the hold).
    ids, paths, lens, statuses, n_long = pack_plans([(1, too_long), (0, failed)], 4, 8, 60, env.dof)
    assert ids.tolist() == [1, 0, 4, 4] and lens.tolist() == [0, 0, 1, 1]
    assert statuses == {"failed": 2} and n_long == 1
    np.testing.assert_allclose(paths[0, :2], long_path[[0, 0]], atol=1e-6)
    assert not np.any(paths[0, 2:])


@pytest.fixture(scope="module")
def lift_trainer():
    t = train.Trainer(resolve_config(SAWYER_TINY + ["--algo", "mopa_sac", "--log-dir", "unused"]))
    yield t
    t.close()


N_LIFT = 4  # SAWYER_TINY's --num-envs


def _lift_hold(t, rs, gripper):
    """Every env about to execute a one-waypoint direct hold of its arm joints with gripper command `gripper`
    (N_LIFT,)."""
    from mopa_jax.rollout import FOLLOW

    n = N_LIFT
    q = rs.env.mjx_data.qpos[:, t.device_steps.env.robot_qpos_ids]
    rs = rs.replace(mode=jnp.full((n,), FOLLOW, jnp.int32), path=rs.path.at[:, 0].set(q).at[:, 1].set(q),
                    path_len=jnp.ones((n,), jnp.int32), path_pos=jnp.zeros((n,), jnp.int32),
                    from_planner=jnp.zeros((n,), bool), gripper=jnp.asarray(gripper, jnp.float32)[:, None],
                    option_obs=rs.env.obs, option_action=jnp.zeros_like(rs.option_action))
    return placed_like_the_trainer(t, rs)


def test_lift_collector_follows_a_planned_path_with_the_lag_compensation(lift_trainer):
    """The collector's plan following on Sawyer (`rollout.step_targets` -> `plan_follow_target`, the original's
    q_des,k = q_des,k-1 + clip(w_k - q, +-dq_step)): env 0 follows an 8-waypoint planner path moving three joints
    0.025-0.031 rad per waypoint, env 1 the same displacements as a direct path (each waypoint targeted as given).
    Env 0 ends within 0.01 rad of the path's end on every joint and with less than half env 1's summed lag (the
    servo lags 0.02-0.03 rad behind a waypoint target: tests/envs/test_plan_following.py)."""
    from mopa_jax.rollout import FOLLOW

    t = lift_trainer
    rs = t.device_steps.init_rollout(jax.random.PRNGKey(23))
    n, n_way = N_LIFT, 8
    q0 = np.asarray(rs.env.mjx_data.qpos[:, t.device_steps.env.robot_qpos_ids])
    delta = np.array([0.2, 0, 0, 0.25, 0, 0.2, 0])
    path = np.repeat(q0[:, None], t.device_steps.spec.max_path_len + 1, 1)
    path[:, : n_way + 1] = q0[:, None] + np.linspace(0, 1, n_way + 1)[None, :, None] * delta
    path[:, n_way + 1:] = path[:, n_way: n_way + 1]
    rs = rs.replace(mode=jnp.full((n,), FOLLOW, jnp.int32), path=jnp.asarray(path, jnp.float32),
                    path_len=jnp.full((n,), n_way, jnp.int32), path_pos=jnp.zeros((n,), jnp.int32),
                    from_planner=jnp.arange(n) == 0, gripper=jnp.zeros((n, 1), jnp.float32),
                    q_des=jnp.asarray(q0, jnp.float32), option_obs=rs.env.obs,
                    option_action=jnp.zeros_like(rs.option_action))
    rs = placed_like_the_trainer(t, rs)
    replay = replay_lib.init(t.device_steps.buffer)
    for k in range(n_way):
        rs, replay, out = advance(t, rs, replay, jax.random.fold_in(jax.random.PRNGKey(23), k))
    assert bool(out.option_mask[0]) and float(out.option.steps[0]) == n_way
    error = np.abs(np.asarray(out.option.next_obs[:2, :7]) - path[:2, n_way])  # (2, 7): planner, direct
    print(f"end error planner {error[0].round(4)}, direct {error[1].round(4)}")
    assert error[0].max() < 0.01, error
    assert error[0].sum() < 0.5 * error[1].sum(), error


def test_lift_reused_segments_carry_the_executed_gripper_command(lift_trainer):
    """A planned Lift path executed with gripper command 1.0 (close): the fingers close along it, and every
    reused sub-segment is labelled 1.0, not 0 (which on Lift means "hold the fingers")."""
    from mopa_jax.action_space import inverse_rescale_action
    from mopa_jax.rollout import WAIT

    t = lift_trainer
    key = jax.random.PRNGKey(21)
    rs = _lift_hold(t, t.device_steps.init_rollout(key), [1.0] * N_LIFT)
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True),
                    option_action=rs.option_action.at[0].set(jnp.array([0.9, 0, 0, 0, 0, 0, 0, 1.0])))
    q0 = np.asarray(rs.path[0, 0])
    n_way, length = 6, t.device_steps.spec.max_path_len
    path = np.zeros((N_LIFT, length + 1, 7), np.float32)
    path[0, : n_way + 1] = q0 + np.linspace(0, 1, n_way + 1)[:, None] * np.array([0.27, 0, 0, 0, 0, 0, 0])
    ids = np.full(N_LIFT, N_LIFT)  # one result (env 0); the other rows are padding (`pack_plans`)
    ids[0] = 0
    rs = t.device_steps.decide.receive(rs, jnp.asarray(ids), jnp.asarray(path), jnp.array([n_way] + [1] * (N_LIFT - 1)))
    replay = replay_lib.init(t.device_steps.buffer)
    for k in range(n_way):
        rs, replay, out = advance(t, rs, replay, jax.random.fold_in(key, k))
    assert bool(out.option_mask[0]) and float(out.option.steps[0]) == n_way
    fingers = np.asarray(out.option.next_obs[0, 14:16])
    assert np.all(fingers > 0.015), f"the closing command was executed along the path: {fingers}"
    m = t.device_steps.spec.reused_per_path
    mask = np.asarray(out.reused_mask).reshape(N_LIFT, m)[0]
    action = np.asarray(out.reused.action).reshape(N_LIFT, m, 8)[0][mask]
    steps = np.asarray(out.reused.steps).reshape(N_LIFT, m)[0][mask]
    assert mask.any()
    np.testing.assert_array_equal(action[:, 7], 1.0)
    # The joint part is f^-1 of the planned displacement (0.045 rad per waypoint on joint 0).
    for a, h in zip(action, steps):
        delta = np.concatenate([[0.045 * h], np.zeros(6), [1.0]])
        np.testing.assert_allclose(a, inverse_rescale_action(delta, t.device_steps.spec.space), atol=1e-4)


def test_lift_failed_plan_moves_neither_arm_nor_fingers(lift_trainer):
    """A failed plan delivered by the trainer's `PlannerLink.deliver` with the decision's gripper command 1.0: one env
    step in which the fingers stay put (the original simulated nothing), stored as H = 1 with the policy's u."""
    from mopa_jax.planner.planner import failed_result
    from mopa_jax.rollout import WAIT

    t = lift_trainer
    key = jax.random.PRNGKey(22)
    rs = _lift_hold(t, t.device_steps.init_rollout(key), [1.0] * N_LIFT)
    u = jnp.array([[0.9, 0, 0, 0, 0, 0, 0, 1.0]] + [[0.0] * 8] * (N_LIFT - 1))
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True), option_action=u)
    obs0 = np.asarray(rs.env.obs[0])
    q0 = obs0[:7]
    waiting = {(0, -1)}
    t.link.stash[(0, -1)] = failed_result(q0, q0 + 0.45, "no exact solution (test)")
    rs = t.link.deliver(Lane(TRAIN_ID_OFFSET, waiting), rs, Counters(), block=False)
    rs, _, out = advance(t, rs, replay_lib.init(t.device_steps.buffer), key)
    assert bool(out.option_mask[0]) and float(out.option.steps[0]) == 1.0
    np.testing.assert_allclose(np.asarray(out.option.action[0]), np.asarray(u[0]))
    after = np.asarray(out.option.next_obs)
    np.testing.assert_allclose(after[0, 14:16], obs0[14:16], atol=1e-3)  # fingers held (start at 0)
    # Arm held (a moving arm would leave by far more: dq_step = 0.05 rad per step).
    np.testing.assert_allclose(after[0, :7], q0, atol=5e-3)
    assert np.all(after[1, 14:16] > 0.015), "env 1's direct step did close its fingers (command 1.0)"


def _grasped_can_qpos(env, can_z: float) -> np.ndarray:
    """Lift qpos with the fingers (pads 0.35 mm in) around the can centred at height `can_z`."""
    from mopa_jax.envs import sawyer_lift
    from mopa_jax.envs.sawyer import cpu_reset
    from mopa_jax.envs.scripted import LIFT_AXES, solve_ik_free

    qpos = cpu_reset(env).qpos.copy()
    qpos[env.finger_qpos_ids] = -0.0115
    can = np.array([0.55, -0.25, can_z])
    qpos[env.robot_qpos_ids] = solve_ik_free(env, qpos, "grip_site", can + [0.0, 0.0, 0.005], LIFT_AXES).q
    adr = env.mj_model.jnt_qposadr[env.mj_model.joint("cube").id]
    yaw = sawyer_lift.CAN_YAW
    qpos[adr:adr + 3], qpos[adr + 3:adr + 7] = can, (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    qpos[env.finger_qpos_ids] = -0.0059
    return qpos


def test_lift_grasp_flag_is_reset_with_the_episode(lift_trainer):
    """Env 0 holds the can at the success height: its step succeeds and the env auto-resets, and its next
    planner request must not attach the can (it lies in the bin, far from the new episode's gripper). Env 1
    holds it on the bin floor: still grasped, so its request attaches the can. Envs 2 and 3 repeat 0 and 1."""
    t = lift_trainer
    env = t.device_steps.env
    key = jax.random.PRNGKey(23)
    rs = t.device_steps.init_rollout(key)
    qpos = np.stack([_grasped_can_qpos(env, 1.25), _grasped_can_qpos(env, 0.8603)] * 2).astype(np.float32)
    data = rs.env.mjx_data.replace(qpos=jnp.asarray(qpos), qvel=jnp.zeros_like(rs.env.mjx_data.qvel))
    rs = rs.replace(env=rs.env.replace(mjx_data=data))
    rs = _lift_hold(t, rs, [1.0] * N_LIFT)
    rs, _, out = advance(t, rs, replay_lib.init(t.device_steps.buffer), key)
    for e in (0, 2):
        assert bool(out.episodes.success[e]) and bool(out.option.done[e]), f"env {e} succeeded: a new episode began"
        assert not bool(out.episodes.mask[e + 1])
    grasped = np.asarray(rs.env.reward_terms["grasped"])
    assert grasped.tolist() == [0.0, 1.0] * 2
    assert np.asarray(rs.env.step_count).tolist() == [0, 1] * 2
    u = jnp.array([[0.9, 0, 0, 0, 0, 0, 0, 0.0]] * N_LIFT)  # joint 0 beyond omega: every env calls the planner
    rs, requests = t.device_steps.decide.route(rs, jax.device_put(u, rs.option_action.sharding))
    assert np.asarray(requests.mask).tolist() == [True] * N_LIFT
    assert np.asarray(requests.attach).tolist() == [False, True] * 2

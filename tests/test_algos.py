"""The paper's other systems and ablations (issue 9): tiny end-to-end runs on reach2d and their pieces.

The runs reuse test_train.py's TINY shapes so that compiled steps shared with it come from the cache.
"""

import csv
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax import replay as replay_lib
from mopa_jax.training import train
from mopa_jax.training.metrics import Counters
from mopa_jax.training.planner_link import TRAIN_ID_OFFSET, Lane
from mopa_jax.action_modes import split_large as _split_large
from mopa_jax.envs import TASK_NAMES
from mopa_jax.training.train_config import ALGORITHMS, resolve_config

# tests/ is on sys.path under pytest (rootdir-less modules)
from test_train import TINY, advance, placed_like_the_trainer


def _rows(log_dir: Path) -> list[dict]:
    return list(csv.DictReader((log_dir / "metrics.csv").open()))


def _run(tmp_path, name: str, *argv: str, steps: int = 400) -> dict:
    log_dir = tmp_path / name
    rc = train.main(TINY + ["--total-steps", str(steps), "--log-dir", str(log_dir), *argv])
    assert rc == 0
    return _rows(log_dir)[-1]


def _stored(tmp_path, name: str, *argv: str) -> replay_lib.Transition:
    """The transitions in the final checkpoint of the TINY reach2d run `name` made with `argv`."""
    return _stored_in(tmp_path / name, TINY + list(argv))


def _stored_in(log_dir: Path, argv: list[str]) -> replay_lib.Transition:
    """The transitions in the final checkpoint of the run in `log_dir` (rows [0, size) of the replay)."""
    trainer = train.Trainer(resolve_config(argv + ["--log-dir", "unused"]), planner_pool=False)
    try:
        template = {"agent": trainer.steps.init_agent(jax.random.PRNGKey(0)),
                    "replay": replay_lib.init(trainer.steps.buffer),
                    "key": jax.random.PRNGKey(0)}
    finally:
        trainer.close()
    replay = ckpt_lib.load(log_dir / "checkpoint", template)["tree"]["replay"]
    return jax.tree.map(lambda x: np.asarray(x[: int(replay.size)]), replay.data)


# ---- ablations on mopa_sac -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def no_direct_naive_run(tmp_path_factory):
    """One MoPA-SAC run with both ablation switches: every decision to the planner (`--no-direct`), invalid
    goals planned as given (`--invalid-target naive`). The two are independent (device routing, host planner),
    so one run serves both tests below."""
    return _run(tmp_path_factory.mktemp("ablations"), "run", "--algo", "mopa_sac", "--no-direct",
                "--invalid-target", "naive")


def test_no_direct_sends_every_action_to_the_planner(no_direct_naive_run):
    last = no_direct_naive_run
    decisions = int(last["transitions"]) - int(last["reused_transitions"])
    assert int(last["plans"]) > 0
    assert int(last["planner_transitions"]) == decisions > 0, "a decision was executed directly"
    assert float(last["mp_fraction"]) == 1.0


def test_naive_invalid_target_never_backs_off(no_direct_naive_run):
    last = no_direct_naive_run
    assert int(last["plans"]) > 0
    # Goals are clipped into the limits on the device, so only a back-off could adjust one.
    assert int(last["plan_goal_adjusted"]) == 0
    assert int(last["plan_failed"]) > 0, "random 1.2-rad goals on reach2d hit the wall; naive must fail them"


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
        steps = train.Trainer(resolve_config(small + ["--algo", algo]), planner_pool=False).steps
        agent = jax.eval_shape(steps.init_agent, key)
        rs = jax.eval_shape(steps.init_rollout, key)
        replay = jax.eval_shape(steps.init_replay)
        stats = jax.eval_shape(lambda: steps.init_stats(Counters(), 8, 1.0))
        # `decide` = sample (per sampling mode; the warm-up flag is data) -> route: the route's shapes follow u's,
        # traced once (under eval_shape a stochastic sample's u would make it trace again: 8 s per IK system).
        for flags in ({}, {"deterministic": True}):
            u = jax.eval_shape(functools.partial(steps.sample_actions, **flags), rs.env.obs, agent.policy_params,
                               key, stats.warmup)
            assert u.shape == (2, steps.spec.action_size) and u.dtype == jnp.float32
        rs2, requests = jax.eval_shape(steps.route, rs, u)
        assert rs2.option_action.shape == (2, steps.spec.action_size)
        assert requests.goal.shape == (2, steps.env.dof)
        target, stepping, q_ref = jax.eval_shape(steps.step_targets, rs)
        assert target.shape == (2, steps.env.dof + steps.env.gripper_dim)
        assert stepping.shape == (2,) and q_ref.shape == (2, steps.env.dof)
        # `step_envs` returns the batch state and the step's results (the same fields, mjx_data dropped).
        env_state, stepped = rs.env, rs.env.replace(mjx_data=None)
        rs3, replay3, stats3, out = jax.eval_shape(steps.finish_and_store, rs, replay, stats, env_state, stepped, key)
        assert out.option.action.shape == (2, steps.spec.action_size)
        assert out.reused_mask.shape == (2 * steps.spec.reused_per_path,)
        assert steps.spec.reused_per_path == (steps.spec.reuse_m if steps.spec.mode.uses_planner else 0)
        assert _signature(rs3) == _signature(rs) and _signature(stats3) == _signature(stats)
        rs4, episodes, _, _ = jax.eval_shape(steps.finish_episodes, rs, env_state, stepped, key)
        assert _signature(rs4) == _signature(rs) and episodes.mask.shape == (2,)
        new_agent, stats4 = jax.eval_shape(steps.pay_debt, agent, replay3, stats3, key)
        assert _signature(new_agent) == _signature(agent) and _signature(stats4) == _signature(stats)


def _signature(tree) -> tuple:
    return jax.tree.structure(tree), [(a.shape, a.dtype) for a in jax.tree.leaves(tree)]


def test_no_obstacles_builds_the_uncluttered_task():
    cluttered = train.Trainer(resolve_config(["--env", "sawyer_assembly", "--algo", "sac", "--log-dir", "x"]))
    clean = train.Trainer(resolve_config(["--env", "sawyer_assembly", "--algo", "sac", "--no-obstacles",
                                          "--log-dir", "x"]))
    assert clean.steps.env.mj_model.nbody < cluttered.steps.env.mj_model.nbody
    assert clean.steps.env.obs_size == cluttered.steps.env.obs_size
    names = {m.steps.env.mj_model.body(i).name for m in (cluttered,) for i in range(m.steps.env.mj_model.nbody)}
    clean_names = {clean.steps.env.mj_model.body(i).name for i in range(clean.steps.env.mj_model.nbody)}
    assert {"0_part0", "1_part1", "2_part2"} <= names and not {"0_part0", "1_part1", "2_part2"} & clean_names


def test_planner_flags_reach_the_pool_workers():
    t = train.Trainer(resolve_config(TINY + ["--planner-algorithm", "rrt_star", "--invalid-target", "naive",
                                             "--no-planner-simplify", "--log-dir", "x"]))
    try:
        assert t.pool._planner_kwargs["algorithm"] == "rrt_star"
        assert t.pool._planner_kwargs["invalid_target"] == "naive"
        assert t.pool._planner_kwargs["simplify"] is False  # raw RRT-Connect paths, as the original code
    finally:
        t.close()
    assert resolve_config(TINY).planner.simplify, "shortcutting is on by default (the paper)"


@pytest.mark.parametrize("argv, message", [
    (["--algo", "sac", "--no-direct"], "--no-direct needs a MoPA algo"),
    (["--algo", "mopa_sac_discrete", "--no-direct"], "--no-direct needs a MoPA algo"),
    (["--algo", "sac", "--invalid-target", "naive"], "needs a MoPA algo"),
    (["--invalid-target", "lazy"], "unknown invalid_target 'lazy'"),
    (["--env", "push2d", "--no-obstacles"], "push2d has no uncluttered variant"),
    (["--algo", "mopa_sac", "--sac-large-h1"], "applies to sac_large only"),
    (["--algo", "sac_large", "--max-path-len", "4"], "up to 10 sub-steps"),
    (["--algo", "mopa_td3", "--td3-policy-delay", "0"], "td3_policy_delay must be >= 1"),
    (["--algo", "mopa_td3", "--td3-target-noise", "-0.1"], "td3_target_noise must be >= 0"),
])
def test_cli_rejects_bad_algo_flags(argv, message, tmp_path, capsys):
    assert train.main(argv + ["--log-dir", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_mopa_systems_use_the_preset_reward_scale_and_baselines_ten():
    for algo in ("mopa_sac", "mopa_td3", "mopa_sac_discrete"):
        assert resolve_config(["--env", "sawyer_lift", "--algo", algo]).sac.reward_scale == 0.5
    assert resolve_config(["--env", "sawyer_lift", "--algo", "sac_large"]).sac.reward_scale == 10.0


# ---- SAC Large -----------------------------------------------------------------------------------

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


def test_sac_large_never_plans_and_stores_multi_step_options(tmp_path):
    # ~5 env steps per decision (E max_j |u_j| = 0.8 of dq_mp 1.2 rad in 0.2 rad sub-steps): ~80 transitions in
    # 400 env steps, so a short warm-up lets one update chunk (32) run.
    last = _run(tmp_path, "large", "--algo", "sac_large", "--start-steps", "4")
    assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
    assert float(last["mp_fraction"]) == 0.0
    assert int(last["updates"]) > 0
    data = _stored(tmp_path, "large", "--algo", "sac_large")
    steps = data.steps
    # u ~ U[-1, 1]^4 times dq_mp = 1.2 rad in dq_step = 0.2 rad sub-steps: options of up to 6 env steps.
    assert steps.min() >= 1 and steps.max() <= 6 and np.mean(steps) > 3
    assert int(last["transitions"]) < 0.5 * int(last["env_steps"])


def test_sac_large_h1_flag_reaches_the_collector():
    t = train.Trainer(resolve_config(TINY + ["--algo", "sac_large", "--sac-large-h1", "--log-dir", "x"]))
    assert t.steps.spec.mode.store_h1 and t.steps.spec.mode.SPLITS_LARGE and not t.steps.spec.mode.uses_planner
    np.testing.assert_allclose(float(t.steps.spec.space.omega), 0.2 / 1.2)  # linear u * dq_mp: dq_step / dq_mp


# ---- MoPA-TD3 ------------------------------------------------------------------------------------

def test_mopa_td3_tiny_run(tmp_path):
    last = _run(tmp_path, "td3", "--algo", "mopa_td3", "--start-steps", "100")
    assert int(last["plans"]) > 0 and 0 < int(last["planner_transitions"]) < int(last["transitions"])
    assert int(last["updates"]) > 0
    assert last["critic_loss"] not in ("", "nan") and last["actor_loss"] not in ("", "nan")
    assert last["alpha"] == "nan"


# ---- MoPA-SAC Discrete ---------------------------------------------------------------------------

def test_mopa_sac_discrete_uses_both_branches_and_stores_the_choice(tmp_path):
    last = _run(tmp_path, "discrete", "--algo", "mopa_sac_discrete", "--start-steps", "100")
    decisions = int(last["transitions"]) - int(last["reused_transitions"])
    assert 0 < int(last["planner_transitions"]) < decisions, "the random policy must pick both branches"
    assert int(last["plans"]) > 0 and int(last["updates"]) > 0
    assert int(last["reused_transitions"]) > 0, "reuse works with the discrete choice (original quirk fixed)"
    data = _stored(tmp_path, "discrete", "--algo", "mopa_sac_discrete")
    assert data.action.shape[1] == 4 + 2
    choice = data.action[:, 4:]
    np.testing.assert_allclose(choice.sum(axis=1), 1.0)
    assert set(np.unique(choice)) <= {0.0, 1.0}
    assert choice[:, 0].sum() > 0 and choice[:, 1].sum() > 0
    # Direct choices are single steps; planner choices may be longer.
    assert np.all(data.steps[choice[:, 0] == 1] == 1)


# ---- SAC IK / MoPA-SAC IK ------------------------------------------------------------------------

def test_sac_ik_steps_directly_in_end_effector_space(tmp_path):
    last = _run(tmp_path, "sac_ik", "--algo", "sac_ik")
    assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
    assert int(last["updates"]) > 0 and last["critic_loss"] not in ("", "nan")
    data = _stored(tmp_path, "sac_ik", "--algo", "sac_ik")
    assert data.action.shape[1] == 2 and np.all(data.steps == 1)
    moved = np.abs(data.next_obs - data.obs).max(axis=1)
    assert np.mean(moved > 1e-4) > 0.5, "IK actions must move the arm"


def test_mopa_sac_ik_routes_ik_targets_to_both_branches(tmp_path):
    # Most random 0.1 m fingertip moves need > 0.1 rad and plan (long options): a shorter warm-up.
    last = _run(tmp_path, "mopa_sac_ik", "--algo", "mopa_sac_ik", "--start-steps", "60")
    assert int(last["plans"]) > 0 and 0 < int(last["planner_transitions"]) < int(last["transitions"])
    assert int(last["reused_transitions"]) > 0, "planned IK paths are reused (end-effector labels)"
    assert int(last["updates"]) > 0


# ---- every system on a Sawyer task ----------------------------------------------------------------

# Batch 4: the env tests' batch (tests/envs/conftest.py), so the trainer's physics step is their program (the
# horizon is data of the compiled step, not part of it).
SAWYER_TINY = ["--env", "sawyer_lift", "--num-envs", "4", "--horizon", "20", "--start-steps", "16",
               "--eval-interval", "60", "--eval-episodes", "2", "--replay-capacity", "2000", "--planner-workers", "1",
               "--update-chunk", "8", "--batch-size", "16", "--ckpt-interval", "60", "--no-progress"]

# algo -> (extra flags, planner used, policy output size on Sawyer Lift: 7 joints + 1 gripper, or IK 3 + 3 + 1)
SAWYER_SYSTEMS = {
    "mopa_sac": ([], True, 8),
    "sac": ([], False, 8),
    # Options of up to 10 steps: few transitions, so a longer run (60 env steps stored ~5, no update chunk).
    "sac_large": (["--start-steps", "2", "--total-steps", "120"], False, 8),
    "sac_ik": ([], False, 7),
    # Plans of several steps each: a 2-transition warm-up, so that 60 env steps store enough for an update chunk
    # (with the default 8 a run stored too few to update once in one run out of several).
    "mopa_sac_ik": (["--ik-action-range", "0.05", "--start-steps", "2"], True, 7),
    "mopa_sac_discrete": ([], True, 8 + 2),
    "mopa_td3": ([], True, 8),
}


# mopa_sac_ik runs in the default suite (IK with rotation and gripper, the planner, IK-labelled reuse, on a
# Sawyer task); the others are `slow` (1-3 min each here): their switches are the same code as on reach2d,
# run end to end above, and their shapes on every task are checked by the trace test.
@pytest.mark.parametrize("algo", [a if a == "mopa_sac_ik" else pytest.param(a, marks=pytest.mark.slow)
                                  for a in SAWYER_SYSTEMS])
def test_every_system_runs_on_sawyer_lift(algo, tmp_path):
    """A tiny end-to-end run per system on Sawyer Lift (gripper, grasp-aware planning, 7-DoF IK with
    rotation); the physics step is compiled once for all of them (`DeviceSteps.step_envs`)."""
    extra, planner, action_size = SAWYER_SYSTEMS[algo]
    log_dir = tmp_path / algo
    # Random warm-up of 8 transitions, then the policy; updates in chunks of 4.
    argv = SAWYER_TINY + ["--algo", algo, "--total-steps", "60", "--start-steps", "8", "--update-chunk", "4", *extra]
    assert train.main(argv + ["--log-dir", str(log_dir)]) == 0
    last = _rows(log_dir)[-1]
    assert int(last["env_steps"]) >= 60 and int(last["updates"]) > 0
    assert last["critic_loss"] not in ("", "nan")
    decisions = int(last["transitions"]) - int(last["reused_transitions"])
    if planner:
        assert int(last["plans"]) > 0 and int(last["planner_transitions"]) > 0
    else:
        assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
        assert float(last["mp_fraction"]) == 0.0
    if algo == "mopa_sac_discrete":
        assert int(last["planner_transitions"]) < decisions, "the random warm-up picks both branches"
    data = _stored_in(log_dir, argv)
    assert data.action.shape[1] == action_size
    assert np.all(np.isfinite(data.obs)) and np.all(np.isfinite(data.reward))
    if algo == "sac_large":
        assert data.steps.max() > 1, "large actions run as multi-step options"
    elif algo in ("sac", "sac_ik"):
        np.testing.assert_array_equal(data.steps, 1)


@pytest.mark.slow
def test_mopa_sac_ik_on_uncluttered_sawyer_lift(tmp_path):
    """End-effector actions with rotation and the gripper entry, the planner, and the no-box Lift."""
    log_dir = tmp_path / "lift_ik"
    # Smaller Cartesian steps than the script's 0.2 m so that some decisions are direct, and a short warm-up
    # with small update chunks so that 60 env steps reach the updates.
    rc = train.main(SAWYER_TINY + ["--algo", "mopa_sac_ik", "--no-obstacles", "--total-steps", "60",
                                   "--ik-action-range", "0.03", "--start-steps", "2", "--update-chunk", "2",
                                   "--log-dir", str(log_dir)])
    assert rc == 0
    last = _rows(log_dir)[-1]
    assert int(last["env_steps"]) >= 60 and int(last["transitions"]) > 0
    assert int(last["plans"]) > 0 and int(last["updates"]) > 0


# ---- Sawyer Lift collector: gripper labels, failed plans, the grasp flag after an auto-reset --------------
# One MoPA-SAC trainer at SAWYER_TINY's shapes: its physics step is the program of the env tests and of the
# Sawyer Lift run above (same task settings and batch), shared in the process.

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
    q = rs.env.mjx_data.qpos[:, t.steps.env.robot_qpos_ids]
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
    rs = t.steps.init_rollout(jax.random.PRNGKey(23))
    n, n_way = N_LIFT, 8
    q0 = np.asarray(rs.env.mjx_data.qpos[:, t.steps.env.robot_qpos_ids])
    delta = np.array([0.2, 0, 0, 0.25, 0, 0.2, 0])
    path = np.repeat(q0[:, None], t.steps.spec.max_path_len + 1, 1)
    path[:, : n_way + 1] = q0[:, None] + np.linspace(0, 1, n_way + 1)[None, :, None] * delta
    path[:, n_way + 1:] = path[:, n_way: n_way + 1]
    rs = rs.replace(mode=jnp.full((n,), FOLLOW, jnp.int32), path=jnp.asarray(path, jnp.float32),
                    path_len=jnp.full((n,), n_way, jnp.int32), path_pos=jnp.zeros((n,), jnp.int32),
                    from_planner=jnp.arange(n) == 0, gripper=jnp.zeros((n, 1), jnp.float32),
                    q_des=jnp.asarray(q0, jnp.float32), option_obs=rs.env.obs,
                    option_action=jnp.zeros_like(rs.option_action))
    rs = placed_like_the_trainer(t, rs)
    replay = replay_lib.init(t.steps.buffer)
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
    rs = _lift_hold(t, t.steps.init_rollout(key), [1.0] * N_LIFT)
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True),
                    option_action=rs.option_action.at[0].set(jnp.array([0.9, 0, 0, 0, 0, 0, 0, 1.0])))
    q0 = np.asarray(rs.path[0, 0])
    n_way, length = 6, t.steps.spec.max_path_len
    path = np.zeros((N_LIFT, length + 1, 7), np.float32)
    path[0, : n_way + 1] = q0 + np.linspace(0, 1, n_way + 1)[:, None] * np.array([0.27, 0, 0, 0, 0, 0, 0])
    ids = np.full(N_LIFT, N_LIFT)  # one result (env 0); the other rows are padding (`pack_plans`)
    ids[0] = 0
    rs = t.steps.receive(rs, jnp.asarray(ids), jnp.asarray(path), jnp.array([n_way] + [1] * (N_LIFT - 1)))
    replay = replay_lib.init(t.steps.buffer)
    for k in range(n_way):
        rs, replay, out = advance(t, rs, replay, jax.random.fold_in(key, k))
    assert bool(out.option_mask[0]) and float(out.option.steps[0]) == n_way
    fingers = np.asarray(out.option.next_obs[0, 14:16])
    assert np.all(fingers > 0.015), f"the closing command was executed along the path: {fingers}"
    m = t.steps.spec.reused_per_path
    mask = np.asarray(out.reused_mask).reshape(N_LIFT, m)[0]
    action = np.asarray(out.reused.action).reshape(N_LIFT, m, 8)[0][mask]
    steps = np.asarray(out.reused.steps).reshape(N_LIFT, m)[0][mask]
    assert mask.any()
    np.testing.assert_array_equal(action[:, 7], 1.0)
    # The joint part is f^-1 of the planned displacement (0.045 rad per waypoint on joint 0).
    for a, h in zip(action, steps):
        delta = np.concatenate([[0.045 * h], np.zeros(6), [1.0]])
        np.testing.assert_allclose(a, inverse_rescale_action(delta, t.steps.spec.space), atol=1e-4)


def test_lift_failed_plan_moves_neither_arm_nor_fingers(lift_trainer):
    """A failed plan delivered by the trainer's `PlannerLink.deliver` with the decision's gripper command 1.0: one env
    step in which the fingers stay put (the original simulated nothing), stored as H = 1 with the policy's u."""
    from mopa_jax.planner.planner import failed_result
    from mopa_jax.rollout import WAIT

    t = lift_trainer
    key = jax.random.PRNGKey(22)
    rs = _lift_hold(t, t.steps.init_rollout(key), [1.0] * N_LIFT)
    u = jnp.array([[0.9, 0, 0, 0, 0, 0, 0, 1.0]] + [[0.0] * 8] * (N_LIFT - 1))
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True), option_action=u)
    obs0 = np.asarray(rs.env.obs[0])
    q0 = obs0[:7]
    waiting = {(0, -1)}
    t.link.stash[(0, -1)] = failed_result(q0, q0 + 0.45, "no exact solution (test)")
    rs = t.link.deliver(Lane(TRAIN_ID_OFFSET, waiting), rs, Counters(), block=False)
    rs, _, out = advance(t, rs, replay_lib.init(t.steps.buffer), key)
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
    env = t.steps.env
    key = jax.random.PRNGKey(23)
    rs = t.steps.init_rollout(key)
    qpos = np.stack([_grasped_can_qpos(env, 1.25), _grasped_can_qpos(env, 0.8603)] * 2).astype(np.float32)
    data = rs.env.mjx_data.replace(qpos=jnp.asarray(qpos), qvel=jnp.zeros_like(rs.env.mjx_data.qvel))
    rs = rs.replace(env=rs.env.replace(mjx_data=data))
    rs = _lift_hold(t, rs, [1.0] * N_LIFT)
    rs, _, out = advance(t, rs, replay_lib.init(t.steps.buffer), key)
    for e in (0, 2):
        assert bool(out.episodes.success[e]) and bool(out.option.done[e]), f"env {e} succeeded: a new episode began"
        assert not bool(out.episodes.mask[e + 1])
    grasped = np.asarray(rs.env.reward_terms["grasped"])
    assert grasped.tolist() == [0.0, 1.0] * 2
    assert np.asarray(rs.env.step_count).tolist() == [0, 1] * 2
    u = jnp.array([[0.9, 0, 0, 0, 0, 0, 0, 0.0]] * N_LIFT)  # joint 0 beyond omega: every env calls the planner
    rs, requests = t.steps.route(rs, jax.device_put(u, rs.option_action.sharding))
    assert np.asarray(requests.mask).tolist() == [True] * N_LIFT
    assert np.asarray(requests.attach).tolist() == [False, True] * 2

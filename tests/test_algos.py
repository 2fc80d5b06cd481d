"""The paper's other systems and ablations (issue 9): tiny end-to-end runs on push2d and their pieces.

The runs reuse test_train.py's TINY shapes so that compiled steps shared with it come from the cache.
"""

import csv
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax import checkpoint as ckpt_lib
from mopa_jax import replay as replay_lib
from mopa_jax import train
from mopa_jax.rollout import _split_large
from mopa_jax.train_config import resolve_config

from test_train import TINY  # tests/ is on sys.path under pytest (rootdir-less test modules)


def _rows(log_dir: Path) -> list[dict]:
    return list(csv.DictReader((log_dir / "metrics.csv").open()))


def _run(tmp_path, name: str, *argv: str, steps: int = 400) -> dict:
    log_dir = tmp_path / name
    rc = train.main(TINY + ["--total-steps", str(steps), "--log-dir", str(log_dir), *argv])
    assert rc == 0
    return _rows(log_dir)[-1]


def _stored(tmp_path, name: str, *argv: str) -> replay_lib.Transition:
    """The transitions in the run's final checkpoint (rows [0, size) of the replay)."""
    config = resolve_config(TINY + ["--log-dir", "unused", *argv])
    trainer = train.Trainer(config)
    try:
        template = {"sac": trainer._init_agent(jax.random.PRNGKey(0)), "replay": replay_lib.init(trainer.buffer),
                    "key": jax.random.PRNGKey(0)}
    finally:
        trainer.close()
    replay = ckpt_lib.load(tmp_path / name / "checkpoint", template)["tree"]["replay"]
    size = int(replay.size)
    return jax.tree.map(lambda x: np.asarray(x[:size]), replay.data)


# ---- ablations on mopa_sac -------------------------------------------------------------------------

def test_no_direct_sends_every_action_to_the_planner(tmp_path):
    last = _run(tmp_path, "nodirect", "--algo", "mopa_sac", "--no-direct")
    decisions = int(last["transitions"]) - int(last["reused_transitions"])
    assert int(last["plans"]) > 0
    assert int(last["planner_transitions"]) == decisions > 0, "a decision was executed directly"
    assert float(last["mp_fraction"]) == 1.0


def test_naive_invalid_target_never_backs_off(tmp_path):
    last = _run(tmp_path, "naive", "--algo", "mopa_sac", "--invalid-target", "naive")
    assert int(last["plans"]) > 0
    # Goals are clipped into the limits on the device, so only a back-off could adjust one.
    assert int(last["plan_goal_adjusted"]) == 0
    assert int(last["plan_failed"]) > 0, "random 1-rad goals on push2d hit obstacles; naive must fail them"


def test_no_obstacles_builds_the_uncluttered_task():
    cluttered = train.Trainer(resolve_config(["--env", "sawyer_assembly", "--algo", "sac", "--log-dir", "x"]))
    clean = train.Trainer(resolve_config(["--env", "sawyer_assembly", "--algo", "sac", "--no-obstacles",
                                          "--log-dir", "x"]))
    assert clean.env.mj_model.nbody < cluttered.env.mj_model.nbody
    assert clean.env.obs_size == cluttered.env.obs_size
    names = {m.env.mj_model.body(i).name for m in (cluttered,) for i in range(m.env.mj_model.nbody)}
    clean_names = {clean.env.mj_model.body(i).name for i in range(clean.env.mj_model.nbody)}
    assert {"0_part0", "1_part1", "2_part2"} <= names and not {"0_part0", "1_part1", "2_part2"} & clean_names


def test_planner_flags_reach_the_pool_workers():
    t = train.Trainer(resolve_config(TINY + ["--planner-algorithm", "rrt_star", "--invalid-target", "naive",
                                             "--log-dir", "x"]))
    try:
        assert t.pool._planner_kwargs["algorithm"] == "rrt_star"
        assert t.pool._planner_kwargs["invalid_target"] == "naive"
    finally:
        t.close()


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
    # ~8 env steps per decision (E max_j |u_j| = 0.8 rad of 0.1 rad sub-steps): ~45 transitions in 400 env
    # steps, so a short warm-up lets one update chunk (32) run.
    last = _run(tmp_path, "large", "--algo", "sac_large", "--start-steps", "4")
    assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
    assert float(last["mp_fraction"]) == 0.0
    assert int(last["updates"]) > 0
    data = _stored(tmp_path, "large", "--algo", "sac_large")
    steps = data.steps
    # u ~ U[-1, 1]^4 times dq_mp = 1 rad in 0.1 rad sub-steps: options of up to 10 env steps.
    assert steps.min() >= 1 and steps.max() <= 10 and np.mean(steps) > 4
    assert int(last["transitions"]) < 0.5 * int(last["env_steps"])


def test_sac_large_h1_flag_reaches_the_collector():
    t = train.Trainer(resolve_config(TINY + ["--algo", "sac_large", "--sac-large-h1", "--log-dir", "x"]))
    assert t.spec.store_h1 and t.spec.split_large and not t.spec.use_planner
    np.testing.assert_allclose(float(t.spec.space.omega), 0.1)  # linear u * dq_mp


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
    assert int(last["reused_transitions"]) == 0
    assert int(last["updates"]) > 0


# ---- one Sawyer run ------------------------------------------------------------------------------

SAWYER_TINY = ["--env", "sawyer_lift", "--num-envs", "2", "--horizon", "20", "--start-steps", "16",
               "--eval-interval", "60", "--eval-episodes", "2", "--replay-capacity", "2000", "--planner-workers", "1",
               "--update-chunk", "8", "--batch-size", "16", "--ckpt-interval", "60", "--no-progress"]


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

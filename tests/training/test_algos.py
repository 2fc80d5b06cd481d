"""The paper's other systems and ablations (issue 9): tiny end-to-end runs on reach2d and their pieces.

The runs reuse the TINY shapes (tests/training/tiny.py) so that compiled steps shared with it come from the cache.
"""


from pathlib import Path

import jax
import numpy as np
import pytest

from mopa_jax import replay as replay_lib
from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax.training import train
from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import SAWYER_TINY, TINY, _rows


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
        template = {"agent": trainer.device_steps.init_agent(jax.random.PRNGKey(0)),
                    "replay": replay_lib.init(trainer.device_steps.buffer),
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


def test_no_obstacles_builds_the_uncluttered_task():
    cluttered = train.Trainer(resolve_config(["--env", "sawyer_assembly", "--algo", "sac", "--log-dir", "x"]))
    clean = train.Trainer(resolve_config(["--env", "sawyer_assembly", "--algo", "sac", "--no-obstacles",
                                          "--log-dir", "x"]))
    assert clean.device_steps.env.mj_model.nbody < cluttered.device_steps.env.mj_model.nbody
    assert clean.device_steps.env.obs_size == cluttered.device_steps.env.obs_size
    names = {m.device_steps.env.mj_model.body(i).name for m in (cluttered,)
             for i in range(m.device_steps.env.mj_model.nbody)}
    clean_names = {clean.device_steps.env.mj_model.body(i).name
                   for i in range(clean.device_steps.env.mj_model.nbody)}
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
    mode = t.device_steps.spec.mode
    assert mode.store_h1 and mode.SPLITS_LARGE and not mode.uses_planner
    np.testing.assert_allclose(float(t.device_steps.spec.space.omega), 0.2 / 1.2)  # linear u * dq_mp: dq_step / dq_mp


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
    rotation); the physics step is compiled once for all of them (`AdvanceSteps.step_envs`)."""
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

"""The trainer end to end on push2d (real MJX, real OMPL pool) and the CLI's input checks."""

import csv
import multiprocessing as mp
from pathlib import Path

import pytest

from mopa_jax import replay as replay_lib
from mopa_jax import train
from mopa_jax.train_config import resolve_config

# Small and fast: 4 envs, 60-step episodes, a short warm-up, one planner worker.
TINY = ["--env", "push2d", "--num-envs", "4", "--horizon", "60", "--start-steps", "200", "--eval-interval", "400",
        "--eval-episodes", "4", "--replay-capacity", "20000", "--planner-workers", "1", "--update-chunk", "32",
        "--batch-size", "64", "--ckpt-interval", "400", "--no-progress"]


def _rows(log_dir: Path) -> list[dict]:
    return list(csv.DictReader((log_dir / "metrics.csv").open()))


@pytest.fixture(scope="module")
def trainer():
    """A MoPA-SAC trainer with the TINY shapes; its compiled steps are shared by the tests below."""
    t = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--log-dir", "unused"]))
    yield t
    t.close()


def test_a_planned_path_becomes_one_smdp_transition_plus_reused_segments(trainer):
    """Install a 6-waypoint path by hand: after 6 steps one option with H = 6 and R = sum gamma^k r_k."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.rollout import FOLLOW, WAIT

    key = jax.random.PRNGKey(3)
    rs = trainer._init_rollout(key)
    params = trainer.networks.init_policy(key)
    # Force env 0 to the planner branch with a large action, the others direct.
    rs, req = trainer._decide(rs, params, key, random_actions=True)
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True),
                    option_action=rs.option_action.at[0].set(jnp.full((4,), 0.9)))
    q0 = np.asarray(rs.path[0, 0])
    n_way = 6
    path = np.zeros((4, trainer.config.max_path_len + 1, 4), np.float32)
    path[0, : n_way + 1] = q0 + np.linspace(0, 1, n_way + 1)[:, None] * np.array([0.0, 0.0, 0.0, 0.5])
    rs = trainer._receive(rs, jnp.array([0, 4, 4, 4]), jnp.asarray(path), jnp.array([n_way, 1, 1, 1]))
    assert int(rs.mode[0]) == FOLLOW
    replay = replay_lib.init(trainer.buffer)
    outs = []
    for k in range(n_way):
        rs, replay, out = trainer._advance(rs, replay, jax.random.fold_in(key, k), False)
        outs.append(out)
    assert all(not bool(o.option_mask[0]) for o in outs[:-1])
    last = outs[-1]
    assert bool(last.option_mask[0])
    assert float(last.option.steps[0]) == n_way
    rewards = np.asarray(rs.seg_reward[0, :n_way])
    expected = sum(0.99 ** k * r for k, r in enumerate(rewards))
    np.testing.assert_allclose(float(last.option.reward[0]), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(last.option.action[0]), 0.9)
    # The robot followed the path through free space: the wrist moved ~0.5 rad in 6 steps (0.083 rad/step,
    # below the actuators' ~0.099 rad/step saturation).
    assert abs(float(rs.env.mjx_data.qpos[0, 3]) - q0[3] - 0.5) < 0.05
    # Reused sub-segments come only from env 0 (the planner path), each with 1 <= H <= 6.
    m = trainer.spec.reuse_m
    mask = np.asarray(last.reused_mask).reshape(4, m)
    assert mask[0].any() and not mask[1:].any()
    steps = np.asarray(last.reused.steps).reshape(4, m)[0][mask[0]]
    assert steps.min() >= 1 and steps.max() <= n_way
    assert int(replay.size) == 0, "store=False must not write to the replay"


@pytest.fixture(scope="module")
def mopa_run(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("mopa") / "run"
    rc = train.main(TINY + ["--algo", "mopa_sac", "--total-steps", "800", "--log-dir", str(log_dir)])
    # (800 steps: two eval rows; the 200-transition warm-up ends near step 300, updates follow.)
    return rc, log_dir


def test_mopa_sac_tiny_run_uses_the_planner_and_stores_both_kinds(mopa_run, trainer):
    rc, log_dir = mopa_run
    assert rc == 0
    rows = _rows(log_dir)
    assert len(rows) == 2 and int(rows[-1]["env_steps"]) >= 800
    last = rows[-1]
    assert int(last["plans"]) > 0, "the planner pool was never called"
    planner = int(last["planner_transitions"])
    assert 0 < planner < int(last["transitions"]), "need both direct and planner transitions"
    assert int(last["reused_transitions"]) > 0
    assert int(last["updates"]) > 0
    for key in ("success_rate", "return", "contact_force", "mp_fraction", "critic_loss"):
        assert rows[-1][key] not in ("", "nan"), key
    assert (log_dir / "checkpoint" / "meta.json").exists()
    assert (log_dir / "config.json").exists()
    assert any((log_dir / "tb").iterdir())
    # Only the module fixture's own pool may still be alive: the run's pool is gone.
    left = {p.pid for p in mp.active_children()} - set(trainer.pool.worker_pids)
    assert not left, f"planner workers left behind: {left}"


def test_resume_continues_the_step_count(mopa_run):
    rc, log_dir = mopa_run
    assert rc == 0
    before = int(_rows(log_dir)[-1]["env_steps"])
    rc = train.main(TINY + ["--algo", "mopa_sac", "--total-steps", str(before + 200), "--log-dir", str(log_dir),
                            "--resume"])
    assert rc == 0
    rows = _rows(log_dir)
    assert int(rows[-1]["env_steps"]) >= before + 200
    assert float(rows[-1]["wall_s"]) > float(rows[-2]["wall_s"])
    assert int(rows[-1]["updates"]) > int(rows[-2]["updates"])


def test_sac_baseline_never_plans(tmp_path):
    log_dir = tmp_path / "sac"
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", "400", "--log-dir", str(log_dir)])
    assert rc == 0
    last = _rows(log_dir)[-1]
    assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
    assert float(last["mp_fraction"]) == 0.0


@pytest.mark.parametrize("argv, message", [
    (["--env", "nope"], "unknown env 'nope'"),
    (["--algo", "ppo"], "unknown algo 'ppo'"),
    (["--total-steps", "-5"], "total_steps must be >= 0"),
    (["--omega", "1.5"], "omega must be in [0, 1)"),
    (["--dq-mp", "0.05"], "dq_mp must be > dq_step"),
    (["--num-envs", "0"], "num_envs must be >= 1"),
    (["--max-minutes", "-1"], "max_minutes must be >= 0"),
])
def test_cli_rejects_bad_input(argv, message, tmp_path, capsys):
    rc = train.main(argv + ["--log-dir", str(tmp_path / "x")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists(), "nothing may be written for a rejected config"


def test_cli_refuses_a_log_dir_holding_another_run(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.csv").write_text("env_steps\n1\n")
    assert train.main(["--log-dir", str(tmp_path / "run")]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert train.main(["--log-dir", str(tmp_path / "empty"), "--resume"]) == 2


def test_config_resolves_presets_and_overrides():
    cfg = resolve_config(["--env", "sawyer_lift", "--omega", "0.3"])
    assert cfg.preset.omega == 0.3 and cfg.preset.dq_mp == 0.5 and cfg.preset.reuse_m == 15
    assert cfg.steps == 1_500_000 and cfg.sac.reward_scale == 0.5
    assert resolve_config(["--algo", "sac"]).sac.reward_scale == 10.0
    assert resolve_config(["--total-steps", "123"]).steps == 123


def test_nan_losses_stop_the_run_with_a_checkpoint(tmp_path, capsys):
    log_dir = tmp_path / "nan"
    # Learning rates of 1e30 blow the networks up within a few updates: a genuine non-finite loss.
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", "2000", "--log-dir", str(log_dir),
                            "--actor-lr", "1e30", "--critic-lr", "1e30"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "non-finite SAC loss at env step" in err
    assert (log_dir / "checkpoint" / "meta.json").exists()


def test_ctrl_c_saves_a_checkpoint_and_resume_picks_it_up(tmp_path, capsys):
    import json
    import os
    import signal
    import threading

    log_dir = tmp_path / "interrupted"
    config = train.prepare_log_dir(resolve_config(TINY + ["--algo", "sac", "--total-steps", "1000000",
                                                          "--log-dir", str(log_dir)]))
    trainer = train.Trainer(config)
    stop = threading.Event()

    def interrupt_after_first_eval():
        # Press Ctrl-C once the run is past its compiles and has logged a row, however slow the machine.
        while not stop.is_set():
            if (log_dir / "metrics.csv").exists():
                os.kill(os.getpid(), signal.SIGINT)
                return
            stop.wait(0.5)

    watcher = threading.Thread(target=interrupt_after_first_eval, daemon=True)
    watcher.start()
    try:
        trainer.run()
    finally:
        stop.set()
        trainer.close()
    assert "interrupted at env step" in capsys.readouterr().err
    meta = json.loads((log_dir / "checkpoint" / "meta.json").read_text())
    steps = meta["counters"]["env_steps"]
    assert 0 < steps < 1_000_000
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", str(steps + 100), "--log-dir", str(log_dir), "--resume"])
    assert rc == 0
    assert int(_rows(log_dir)[-1]["env_steps"]) >= steps + 100


def test_max_minutes_stops_with_a_final_row_and_checkpoint(tmp_path, capsys):
    import json

    log_dir = tmp_path / "budget"
    # 0.6 s of budget: the deadline passes during the first loop iteration (compiles take longer).
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", "1000000", "--log-dir", str(log_dir),
                            "--max-minutes", "0.01"])
    assert rc == 0
    assert "--max-minutes 0.01 reached at env step" in capsys.readouterr().err
    rows = _rows(log_dir)
    steps = json.loads((log_dir / "checkpoint" / "meta.json").read_text())["counters"]["env_steps"]
    assert 0 < steps < 1_000_000 and int(rows[-1]["env_steps"]) == steps

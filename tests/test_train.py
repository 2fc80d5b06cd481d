"""The trainer end to end on push2d (real MJX, real OMPL pool) and the CLI's input checks."""

import contextlib
import csv
import dataclasses
import io
import json
import multiprocessing as mp
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

from mopa_jax import checkpoint as ckpt_lib
from mopa_jax import evaluate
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


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _children() -> set[int]:
    return {p.pid for p in mp.active_children()}


@pytest.fixture(scope="module")
def mopa_run(tmp_path_factory, trainer):
    """An 800-step MoPA-SAC run in two parts, the fault injection of issue 21.

    Part 1 (the Trainer, real pool): at the first eval row (step 400) its planner worker is SIGKILLed; once
    the pool has started the replacement, Ctrl-C (SIGINT) stops the run. Part 2: `--log-dir DIR --resume`
    and nothing else finishes it from the checkpoint. (800 steps: two eval rows; the 200-transition warm-up
    ends near step 300, updates follow.) Returns what the tests below check.
    """
    log_dir = tmp_path_factory.mktemp("mopa") / "run"
    config = train.prepare_log_dir(resolve_config(TINY + ["--algo", "mopa_sac", "--total-steps", "800",
                                                          "--log-dir", str(log_dir)]))
    before = _children()  # the module's `trainer` fixture's worker
    part1 = train.Trainer(config)
    seen, stop, events = set(part1.pool.worker_pids), threading.Event(), []

    def kill_a_worker_then_interrupt():
        while not stop.is_set() and not (log_dir / "metrics.csv").exists():  # past the compiles, one row logged
            stop.wait(0.05)
        if stop.is_set():
            return
        victim = part1.pool.worker_pids[0]
        os.kill(victim, signal.SIGKILL)
        events.append(("killed", victim))
        while not stop.is_set() and part1.pool.num_restarts < 1:
            stop.wait(0.02)
        seen.update(part1.pool.worker_pids)
        if stop.is_set():  # the run ended first: no Ctrl-C for pytest itself
            return
        part1.pool.wait_ready(timeout=120)  # the replacement plans again
        events.append(("restarted", tuple(part1.pool.worker_pids)))
        if not stop.is_set():
            os.kill(os.getpid(), signal.SIGINT)

    watcher = threading.Thread(target=kill_a_worker_then_interrupt, daemon=True)
    watcher.start()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            part1.run()
    finally:
        stop.set()
        watcher.join()
        part1.close()
    sac, replay, meta = evaluate.load_agent(trainer, log_dir / "checkpoint")
    interrupted = {"events": events, "stderr": err.getvalue(), "left_behind": _children() - before,
                   "alive": {pid for pid in seen if _alive(pid)}, "metrics": (log_dir / "metrics.csv").read_text(),
                   "meta": meta, "replay_size": int(replay.size), "agent_step": int(sac.step)}
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = train.main(["--log-dir", str(log_dir), "--resume"])
    sac, replay, meta = evaluate.load_agent(trainer, log_dir / "checkpoint")
    resumed = {"rc": rc, "stderr": err.getvalue(), "left_behind": _children() - before, "meta": meta,
               "replay_size": int(replay.size), "agent_step": int(sac.step)}
    return log_dir, interrupted, resumed


def test_mopa_sac_tiny_run_uses_the_planner_and_stores_both_kinds(mopa_run, trainer):
    log_dir, _, resumed = mopa_run
    assert resumed["rc"] == 0, resumed["stderr"]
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


def test_killed_worker_and_ctrl_c_then_resume_from_the_log_dir_alone(mopa_run):
    log_dir, interrupted, resumed = mopa_run
    kinds = [kind for kind, _ in interrupted["events"]]
    assert kinds == ["killed", "restarted"], interrupted["events"]
    assert interrupted["events"][0][1] not in interrupted["events"][1][1], "the killed worker was replaced"
    # Both exits leave no worker behind: the killed one, its replacement, the resumed run's.
    assert not interrupted["alive"] and not interrupted["left_behind"], interrupted
    assert not resumed["left_behind"], resumed
    # Ctrl-C stopped the run short of its 800 steps, after the first eval row, with a checkpoint.
    before = interrupted["meta"]["counters"]
    assert 400 <= before["env_steps"] < 800
    assert f"interrupted at env step {before['env_steps']}; checkpoint saved" in interrupted["stderr"]
    assert f"resuming mopa_sac on push2d at env step {before['env_steps']} of 800 " in resumed["stderr"]
    assert interrupted["metrics"].count("\n") == 2  # header + the row at step 400
    # The resume went on from the checkpoint: the same rows plus one appended, at the run's total.
    text = (log_dir / "metrics.csv").read_text()
    assert text.startswith(interrupted["metrics"]) and text.count("\n") == 3
    rows = _rows(log_dir)
    assert int(rows[-1]["env_steps"]) >= 800 and float(rows[-1]["wall_s"]) > float(rows[0]["wall_s"])
    after = resumed["meta"]["counters"]
    assert after["env_steps"] >= 800 and after["transitions"] > before["transitions"]
    assert after["updates"] > before["updates"] > 0
    # The replay and the agent were restored, not rebuilt: the replay holds every stored transition and the
    # agent's own update count matches the run's.
    capacity = 20000
    assert interrupted["replay_size"] == min(capacity, before["transitions"])
    assert resumed["replay_size"] == min(capacity, after["transitions"])
    assert interrupted["agent_step"] == before["updates"] and resumed["agent_step"] == after["updates"]
    config = json.loads((log_dir / "config.json").read_text())
    assert config["total_steps"] == 800 and config["resume"] is False and config["num_envs"] == 4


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
    (["--replay-capacity", "10", "--start-steps", "100"],
     "replay_capacity = 10 must be >= batch_size = 256 and >= start_steps = 100"),
    (["--replay-capacity", "5000"], "replay_capacity = 5000 must be >= batch_size = 256 and >= start_steps = 10000"),
    (["--replay-capacity", "100", "--start-steps", "0", "--batch-size", "128"],
     "replay_capacity = 100 must be >= batch_size = 128"),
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


def test_cli_names_a_log_dir_it_cannot_create_or_write(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    assert train.main(["--log-dir", str(afile / "run")]) == 2  # its parent is a file
    err = capsys.readouterr().err
    assert err.strip() == f"error: cannot create or write the log dir {afile / 'run'}: Not a directory"
    assert train.main(["--log-dir", str(afile)]) == 2
    assert capsys.readouterr().err.strip() == f"error: log dir {afile} is a file, not a directory; choose another --log-dir"
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert train.main(["--log-dir", str(locked / "run")]) == 2
        assert f"cannot create or write the log dir {locked / 'run'}: Permission denied" in capsys.readouterr().err


def _saved_run(tmp_path, *flags, steps=None) -> Path:
    """A log dir as a TINY MoPA-SAC run leaves it (config.json, and a checkpoint at env step `steps`), built
    without compiling anything: the checkpoint's arrays are a stand-in."""
    log_dir = tmp_path / "run"
    config = train.prepare_log_dir(resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir), *flags]))
    if steps is not None:
        meta = {"counters": train.Counters(env_steps=steps).to_dict(), "config": json.loads(config.to_json())}
        ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    return log_dir


def test_resume_takes_the_saved_config_and_only_the_flags_given(tmp_path):
    log_dir = _saved_run(tmp_path)
    saved = resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir)])
    alone = resolve_config(["--log-dir", str(log_dir), "--resume"])
    assert alone == dataclasses.replace(saved, resume=True)
    more = resolve_config(["--log-dir", str(log_dir), "--resume", "--total-steps", "2000", "--critic-lr", "1e-3",
                           "--omega", "0.5", "--progress", "--num-envs", "4"])  # --num-envs as saved: accepted
    assert more == dataclasses.replace(saved, resume=True, total_steps=2000, progress=True,
                                       sac=dataclasses.replace(saved.sac, critic_lr=1e-3),
                                       preset=saved.preset.replace(omega=0.5))
    # The full first command plus --resume (the old way) gives the same config.
    assert resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir), "--resume"]) == alone


@pytest.mark.parametrize("flags, named", [
    (["--num-envs", "8"], "--num-envs 8 (it has --num-envs 4)"),
    (["--replay-capacity", "50000"], "--replay-capacity 50000 (it has --replay-capacity 20000)"),
    (["--hidden", "32", "32"], "--hidden 32 32 (it has --hidden 256 256)"),
    (["--algo", "sac"], "--algo sac (it has --algo mopa_sac)"),
    (["--env", "sawyer_lift"], "--env sawyer_lift (it has --env push2d)"),
    (["--batch-size", "128", "--reuse-m", "3"], "--reuse-m 3 (it has --reuse-m 30), --batch-size 128 (it has "
                                                "--batch-size 64)"),
])
def test_resume_refuses_a_flag_that_sets_a_shape(flags, named, tmp_path, capsys):
    log_dir = _saved_run(tmp_path, steps=400)
    assert train.main(["--log-dir", str(log_dir), "--resume", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --resume cannot change {named} of the run in {log_dir}: ") and err.count("\n") == 1


def test_resume_mismatches_are_one_line_errors(tmp_path, capsys):
    def refused(argv=None) -> str:
        assert train.main(argv or ["--log-dir", str(log_dir), "--resume"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --resume") and err.count("\n") == 1, err
        return err

    log_dir = tmp_path / "nothing"
    assert "no run in" in refused()
    log_dir = _saved_run(tmp_path)
    assert f"the run in {log_dir} has no checkpoint yet" in refused()
    ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta={"counters": {}})
    assert "has no env step count" in refused()
    (log_dir / "checkpoint" / "meta.json").write_text("{not json")
    assert "cannot read" in refused()
    meta = {"counters": train.Counters(env_steps=800).to_dict(), "config": json.loads((log_dir / "config.json").read_text())}
    ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    assert f"the run in {log_dir} is done (800 of 800 env steps); pass a larger --total-steps" in refused()
    meta["config"]["num_envs"] = 8  # another run's checkpoint, or config.json edited by hand
    ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    assert "has num_envs = 8, the run's config has 4" in refused(["--log-dir", str(log_dir), "--resume",
                                                                  "--total-steps", "2000"])
    (log_dir / "config.json").write_text("[1, 2]")
    assert "is not a training config" in refused()
    (log_dir / "config.json").write_text('{"preset": {}, "sac": {}, "unknown_field": 1}')
    assert "does not fit this version's TrainConfig" in refused()


def test_a_checkpoint_that_does_not_fit_names_the_array(tmp_path):
    tree = {"replay": {"obs": np.zeros((50, 3), np.float32)}, "key": np.zeros(2, np.uint32)}
    ckpt_lib.save(tmp_path / "ckpt", tree, meta={"counters": {}})
    assert ckpt_lib.load(tmp_path / "ckpt", tree)["tree"]["replay"]["obs"].shape == (50, 3)
    wider = {"replay": {"obs": np.zeros((80, 3), np.float32)}, "key": np.zeros(2, np.uint32)}
    with pytest.raises(ckpt_lib.CheckpointError, match=r"replay\.obs is float32\[50, 3\], the run expects "
                                                       r"float32\[80, 3\]"):
        ckpt_lib.load(tmp_path / "ckpt", wider)
    with pytest.raises(ckpt_lib.CheckpointError, match="has 2 arrays, the run expects 1"):
        ckpt_lib.load(tmp_path / "ckpt", {"key": np.zeros(2, np.uint32)})
    (tmp_path / "ckpt" / "arrays.npz").write_bytes(b"truncated")
    with pytest.raises(ckpt_lib.CheckpointError, match="cannot read .*arrays.npz"):
        ckpt_lib.load(tmp_path / "ckpt", tree)


def test_progress_bar_keeps_the_total_after_a_resume(capsys):
    bar = train._progress(1500, 1048, True)
    for _ in range(120):  # 4 envs per iteration: the last one passes the total
        bar.update(train._bar_steps(bar, 4, 1500))
    bar.close()
    err = capsys.readouterr().err
    assert "1048/1500" in err and "1500/1500" in err and "1528" not in err  # not "1528step", without a total


def test_ctrl_c_while_starting_up_is_one_line(tmp_path, monkeypatch, capsys):
    def interrupted_build(config):  # Ctrl-C while the Trainer builds (before the loop's handler is set)
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "Trainer", interrupted_build)
    assert train.main(TINY + ["--log-dir", str(tmp_path / "run")]) == 130
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("interrupted outside the training loop (starting up or saving)")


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

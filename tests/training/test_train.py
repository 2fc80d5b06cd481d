"""The trainer end to end on reach2d (real MJX, real OMPL pool): tiny runs, their metrics, status lines, reads,
faults and resume, best checkpoints, evaluation batches, stops."""

import contextlib
import io
import json
import multiprocessing as mp
import os
import signal
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest

from mopa_jax import parallel
from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax.training import evaluate
from mopa_jax.training import programs
from mopa_jax.training import run_dir
from mopa_jax.training import status as status_lib
from mopa_jax.training import train
from mopa_jax.training.train_config import resolve_config
from tests.training.test_checkpoint import damage
from tests.training.tiny import TINY, _cwd, _rows, _status_steps


def load_run(trainer, ckpt_dir: Path):
    """(agent, replay, meta) of the checkpoint in `ckpt_dir`, in the structure of `trainer`'s steps."""
    import jax

    steps = trainer.device_steps
    template = {train.AGENT_KEY: jax.eval_shape(steps.init_agent, jax.random.PRNGKey(0)),
                "replay": jax.eval_shape(steps.init_replay), "key": jax.random.PRNGKey(0)}
    restored = ckpt_lib.load(ckpt_dir, template)
    return restored["tree"][train.AGENT_KEY], restored["tree"]["replay"], restored["meta"]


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
    and nothing else finishes it from the checkpoint. 800 steps: two eval rows. The warm-up is 100 transitions:
    by step 400 a run has stored about 230 (seed 0: 234 on 2026-12-16), but the count follows the plans'
    lengths, which follow the planner's timing, and TINY's 200 left a CI run without any update before the
    interrupt. A status line is due every loop iteration (`--status-interval-s 0.001`, host-only: the same
    compiled steps); both parts' stdout is kept. Returns what the tests below check.
    """
    base = tmp_path_factory.mktemp("mopa")
    log_dir = base / "run"
    with _cwd(base):  # `--log-dir run`, relative, as a user types it: part 1's saves and Ctrl-C checkpoint
        config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "mopa_sac", "--total-steps", "800",
                                                                "--start-steps", "100", "--status-interval-s",
                                                                "0.001", "--log-dir", "run"]))
    assert config.log_dir == str(log_dir)
    before = _children()  # the session fixture `trainer`'s worker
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
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            part1.run()
    finally:
        stop.set()
        watcher.join()
        part1.close()
    sac, replay, meta = load_run(trainer, log_dir / "checkpoint")
    interrupted = {"events": events, "stderr": err.getvalue(), "left_behind": _children() - before,
                   "alive": {pid for pid in seen if _alive(pid)}, "metrics": (log_dir / "metrics.csv").read_text(),
                   "meta": meta, "replay_size": int(replay.size), "agent_step": int(sac.step),
                   "stdout": out.getvalue()}
    err, out = io.StringIO(), io.StringIO()
    # The resume from another working directory, the run's folder relative to it.
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), _cwd(base.parent):
        rc = train.main(["--log-dir", f"{base.name}/run", "--resume"])
    sac, replay, meta = load_run(trainer, log_dir / "checkpoint")
    resumed = {"rc": rc, "stderr": err.getvalue(), "left_behind": _children() - before, "meta": meta,
               "replay_size": int(replay.size), "agent_step": int(sac.step), "stdout": out.getvalue()}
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
    assert int(last["plan_too_long"]) >= 0  # counted (60-step episodes: some 1.2-rad plans are longer)
    assert 0 <= int(last["contact_overflow_steps"]) <= int(last["env_steps"])
    for key in ("success_rate", "return", "contact_force", "mp_fraction", "critic_loss"):
        assert rows[-1][key] not in ("", "nan"), key
    # The learning diagnostics: the three kinds of stored transitions, the planner options' H, the critics' Q;
    # reach2d's shaping is <= 0, so its Q bound before any success is 0 (config.json's derived section).
    kinds = int(last["direct_transitions"]) + planner + int(last["reused_transitions"])
    assert int(last["direct_transitions"]) > 0 and kinds == int(last["transitions"])
    assert 0.0 <= float(last["direct_fraction"]) <= 1.0
    assert 1.0 <= float(last["planner_h_mean"]) <= float(last["planner_h_max"]) <= 60
    assert np.isfinite(float(last["q_mean"])) and np.isfinite(float(last["target_q_mean"]))
    assert json.loads((log_dir / "config.json").read_text())["derived"] == {"max_step_reward": 0.0, "q_bound": 0.0}
    assert (log_dir / "checkpoint" / "meta.json").exists()
    assert (log_dir / "config.json").exists()
    assert any((log_dir / "tb").iterdir())
    # Only the session fixture's own pool may still be alive: the run's pool is gone.
    left = {p.pid for p in mp.active_children()} - set(trainer.pool.worker_pids)
    assert not left, f"planner workers left behind: {left}"


TIMING_COLUMNS = {"wall_s", "steps_per_s", "decisions_per_s"} | {f"time_{p}" for p in status_lib.PHASES + ("other",)}


def _run_rows(log_dir: Path, flags: list[str]) -> list[dict]:
    """metrics.csv of a 1,200-step TINY MoPA-SAC run (its own pool of 2 planner workers), timing columns left out."""
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "mopa_sac", "--total-steps", "1200",
                                                            "--planner-workers", "2", "--log-dir", str(log_dir),
                                                            *flags]))
    t = train.Trainer(config)
    try:
        t.run()
    finally:
        t.close()
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in _rows(log_dir)]


def test_the_same_seed_gives_the_same_run(tmp_path, trainer):
    """Two MoPA-SAC runs of one seed in the reproducible mode (the default on the CPU) write the same metrics.csv but
    for its timing columns: every plan is installed at the iteration that asked for it, and the planner's answers
    do not depend on which worker gives them or when. Fast mode (--no-reproducible) installed plans as they
    finished: two runs differed from the first row on (2026-12-24: 401 vs 403 env steps at the first eval)."""
    assert trainer.config.is_reproducible  # JAX runs on the CPU here
    first = _run_rows(tmp_path / "a", [])
    again = _run_rows(tmp_path / "b", [])
    assert len(first) == 3 and [int(r["env_steps"]) for r in first] == [400, 800, 1200]  # 4 envs step every iteration
    assert int(first[-1]["plan_planned"]) > 0 and int(first[-1]["updates"]) > 0
    for row, (a, b) in enumerate(zip(first, again)):
        assert a == b, (row, {k: (a[k], b[k]) for k in a if a[k] != b[k]})


def test_status_lines_report_the_run_from_the_first_iteration_on(mopa_run):
    """With --no-progress the status lines go to stdout, one per loop iteration here, the first before the
    first eval (right after the compiles), their env step counts growing; the resume goes on printing them
    from its checkpoint's step (the interval is part of the saved config)."""
    _, interrupted, resumed = mopa_run
    first = _status_steps(interrupted["stdout"], 800)
    assert len(first) >= 20 and 0 < first[0] <= 4 and first[-1] >= 400  # 4 envs: at most 4 steps an iteration
    assert all(a <= b for a, b in zip(first, first[1:])) and first[-1] > first[0]
    assert "planner " in interrupted["stdout"]  # MoPA-SAC: the planner's share and plans/s
    assert " H " in interrupted["stdout"] and "(bound 0.0)" in interrupted["stdout"]  # planner H, Q vs its bound
    steps = interrupted["meta"]["counters"]["env_steps"]
    second = _status_steps(resumed["stdout"], 800)
    assert steps < second[0] <= steps + 4 and second[-1] >= 800
    assert all(a <= b for a, b in zip(second, second[1:]))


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
    assert f"resuming mopa_sac on reach2d at env step {before['env_steps']} of 800 " in resumed["stderr"]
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


def test_best_keeps_the_first_of_the_best_evaluations_across_the_resume(mopa_run):
    """`best/` holds the agent of the run's first best evaluation; the resumed part knows the best of part 1 (else
    its own first row would replace it)."""
    log_dir, _, _ = mopa_run
    rows = _rows(log_dir)
    top = max(float(r["success_rate"]) for r in rows)
    first = next(r for r in rows if float(r["success_rate"]) == top)
    best = ckpt_lib.read_meta(log_dir / train.BEST_DIR)["best"]
    assert best["env_steps"] == int(first["env_steps"]) and best["success_rate"] == pytest.approx(top, abs=1e-4)


def test_best_is_saved_when_an_evaluation_beats_every_earlier_one(tmp_path):
    """Evaluations scripted to 0.0, 0.25, 0.5, 0.5: `best/` is the agent of the third (a tie keeps the earlier one),
    loadable on its own, with fewer updates than the final agent."""
    import jax

    # TINY's compiled shapes; warm-up, total and eval interval are data and host settings: 4 evals in 200 env steps.
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "sac", "--total-steps", "200", "--eval-interval",
                                                            "50", "--start-steps", "50",
                                                            "--log-dir", str(tmp_path / "run")]))
    trainer = train.Trainer(config)
    scripted = iter([0.0, 0.25, 0.5, 0.5])
    metrics = {"return": 0.0, "contact_force": 0.0, "episode_length": 60.0, "mp_fraction": 0.0,
               "eval_contact_overflow_steps": 0}
    trainer.evaluator.run_many = lambda agents, key, on_step=None: [{"success_rate": next(scripted), **metrics}
                                                                    for _ in agents]
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = _rows(tmp_path / "run")
    assert [float(r["success_rate"]) for r in rows] == [0.0, 0.25, 0.5, 0.5]
    meta = ckpt_lib.read_meta(tmp_path / "run" / train.BEST_DIR)
    assert meta["best"] == {"env_steps": int(rows[2]["env_steps"]), "success_rate": 0.5}
    assert meta["counters"]["env_steps"] == int(rows[2]["env_steps"])
    best, _ = evaluate.load_agent(trainer.device_steps, tmp_path / "run" / train.BEST_DIR)
    final, _ = evaluate.load_agent(trainer.device_steps, tmp_path / "run" / "checkpoint")
    assert 0 < int(jax.device_get(best.step)) < int(jax.device_get(final.step))
    assert evaluate.find_run(tmp_path / "run" / train.BEST_DIR) == (tmp_path / "run", tmp_path / "run" / "best")
    # best/ keeps its last two agents too (0.5 and 0.25); with the newest damaged, evaluate takes the other, in a line.
    kept = ckpt_lib.list_checkpoints(tmp_path / "run" / train.BEST_DIR)
    assert [m["best"]["success_rate"] for _, m in kept] == [0.5, 0.25]
    damage(kept[0][0], "no_metadata")
    lines = []
    older, meta = evaluate.load_agent(trainer.device_steps, tmp_path / "run" / train.BEST_DIR, log=lines.append)
    assert meta["best"] == {"env_steps": int(rows[1]["env_steps"]), "success_rate": 0.25}
    assert 0 < int(jax.device_get(older.step)) < int(jax.device_get(best.step))
    assert lines == [f"warning: evaluate: skipped the checkpoint of env step {rows[2]['env_steps']}: cannot read "
                     f"{kept[0][0]}: file _METADATA is missing; evaluating the previous checkpoint {kept[1][0]} "
                     f"(env step {rows[1]['env_steps']}) ({int(rows[2]['env_steps']) - int(rows[1]['env_steps'])} "
                     f"env steps older)"]


def test_evaluation_points_wait_for_a_full_batch_and_keep_their_own_counters(tmp_path):
    """Two episodes per evaluation in TINY's 4-env batch: two points a batch. The four points of a 200-step run are
    evaluated two at a time, after the second and the fourth; each row holds its point's env steps, and `best/` the
    agent and counters of the third point (scripted 0.0, 0.25, 0.5, 0.5), not of the fourth it was evaluated with."""
    import jax

    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "sac", "--total-steps", "200", "--eval-interval",
                                                            "50", "--start-steps", "50", "--eval-episodes", "2",
                                                            "--log-dir", str(tmp_path / "run")]))
    trainer = train.Trainer(config)
    assert trainer.evaluator.policies == 2
    scripted, batches = iter([0.0, 0.25, 0.5, 0.5]), []
    metrics = {"return": 0.0, "contact_force": 0.0, "episode_length": 60.0, "mp_fraction": 0.0,
               "eval_contact_overflow_steps": 0, "eval_env_steps": 240}

    def run_many(agents, key, on_step=None):
        batches.append([int(jax.device_get(a.step)) for a in agents])
        return [{"success_rate": next(scripted), **metrics} for _ in agents]

    trainer.evaluator.run_many = run_many
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = _rows(tmp_path / "run")
    assert [int(r["env_steps"]) for r in rows] == [52, 100, 152, 200]  # 4 envs a step: the first step past 50 ...
    assert [len(b) for b in batches] == [2, 2] and batches[0][0] < batches[0][1] < batches[1][0] < batches[1][1]
    meta = ckpt_lib.read_meta(tmp_path / "run" / train.BEST_DIR)
    assert meta["best"] == {"env_steps": 152, "success_rate": 0.5} and meta["counters"]["env_steps"] == 152
    best, _ = evaluate.load_agent(trainer.device_steps, tmp_path / "run" / train.BEST_DIR)
    assert int(jax.device_get(best.step)) == batches[1][0]
    assert float(rows[0]["time_eval"]) == 0.0 and "time_other" in rows[0]  # no evaluation ran in the first window


@pytest.mark.parametrize("algo, per_call, reads_per_iteration", [("mopa_sac", 1, 1), ("sac", 1, 0), ("sac", 4, 0)])
def test_an_iteration_reads_the_device_once_with_a_planner_and_never_without(algo, per_call, reads_per_iteration,
                                                                             tmp_path, monkeypatch):
    """Device-to-host reads over 12 loop iterations (the loop's `Trainer.next_iterations`: warm-up, stores and update
    chunks included; SAC also as 3 calls of 4 iterations, `--iterations-per-call 4`). Explicit reads
    (`jax.device_get`) are counted, and so are implicit ones: every fetch of a device array's value outside them
    (`bool`, `int`, `float`, `.item()`, `.tolist()` of a `jax.Array` go through `ArrayImpl._value`; on an
    accelerator `jax.transfer_guard_device_to_host("disallow")` also refuses them, on the CPU it sees none). A
    MoPA-SAC iteration reads once, the planner requests (the "finite" flag rides along), a SAC iteration never
    (after two calls that trace the steps);
    the device statistics read afterwards hold the iterations' env steps (the host's own count), stores and
    updates, the same in one call as one by one."""
    import jax
    from jax._src import array as jax_array

    config = resolve_config(TINY + ["--algo", algo, "--start-steps", "8", "--iterations-per-call", str(per_call),
                                    "--log-dir", str(tmp_path / "run")])
    trainer = train.Trainer(config)
    explicit, implicit, inside = [], [], []
    device_get, value = jax.device_get, jax_array.ArrayImpl._value

    def counted_device_get(tree):
        explicit.append(len(jax.tree.leaves(tree)))
        inside.append(True)
        try:
            return device_get(tree)
        finally:
            inside.pop()

    def counted_value(array):
        if not inside and array._npy_value is None:  # a fetch from the device, not the cached copy
            implicit.append(array.shape)
        return value.fget(array)

    try:
        ckpt_dir = tmp_path / "run" / "checkpoint"
        # Two calls on a state of their own first: tracing reads the constants the steps close over (the MJX model),
        # and a fresh state's types differ from a stepped one's (the second call traces again).
        warm, warm_log = trainer.start(ckpt_dir)
        for _ in range(2):
            warm, _ = trainer.next_iterations(warm, warm_log, ckpt_dir)
        state, log = trainer.start(ckpt_dir)
        stepped = 0
        monkeypatch.setattr(jax, "device_get", counted_device_get)
        monkeypatch.setattr(jax_array.ArrayImpl, "_value", property(counted_value))
        with jax.transfer_guard_device_to_host("disallow"):
            for _ in range(12 // per_call):
                state, n = trainer.next_iterations(state, log, ckpt_dir)
                stepped += n
            jax.block_until_ready(state)
        monkeypatch.undo()
        assert not implicit, implicit
        assert len(explicit) == 12 * reads_per_iteration, explicit
        trainer.read_stats_or_stop(ckpt_dir, state, log)
    finally:
        trainer.close()
    c = log.counters
    assert c.env_steps == stepped and bool(log.finite)
    if algo == "sac":  # 4 one-step options an iteration; debt from the 2nd (8 stored): 44 = one chunk of 32 + 12
        assert (stepped, c.transitions, c.updates, c.update_debt) == (48, 48, 32, 12.0)
        assert c.plans == 0
    else:  # plans came back (the upload) and were installed: at once in the reproducible mode (the CPU default),
        # so every env steps every iteration; in the fast mode envs waiting for a plan do not step
        assert (stepped == 48 if config.is_reproducible else 0 < stepped < 48) and c.plans > 0
        assert c.updates % 32 == 0
        assert c.updates + c.update_debt <= c.transitions


def test_sac_baseline_never_plans(tmp_path, capsys):
    log_dir = tmp_path / "sac"
    with _cwd(tmp_path):  # a relative --log-dir: the final checkpoint is saved there too
        rc = train.main(TINY + ["--algo", "sac", "--total-steps", "400", "--log-dir", "sac"])
    assert rc == 0, capsys.readouterr().err
    assert ckpt_lib.read_meta(log_dir / "checkpoint")["counters"]["env_steps"] == 400
    # The default 60 s interval still prints the first status line (after the compiles), without a planner.
    out = capsys.readouterr().out
    assert _status_steps(out, 400)[0] == 4  # the first iteration steps every env
    assert all("plans/s" not in line for line in out.splitlines() if line.startswith("["))
    last = _rows(log_dir)[-1]
    assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
    assert float(last["mp_fraction"]) == 0.0


def test_main_resolves_the_device_count_once(tmp_path, monkeypatch, capsys):
    """`main` resolves the device count before it claims the log dir and hands it to the steps' build, which does
    not resolve it again (with the build cache emptied, so this run builds its steps)."""
    calls = []
    resolve = parallel.resolve_devices

    def counted(*args):
        calls.append(args)
        return resolve(*args)

    monkeypatch.setattr(parallel, "resolve_devices", counted)
    monkeypatch.setattr(programs, "_DEVICE_STEPS", OrderedDict())  # restored after the test: the shared steps stay
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", "8", "--log-dir", str(tmp_path / "run")])
    assert rc == 0, capsys.readouterr().err
    assert calls == [(0, 4, 64, 20000)]
    assert len(programs._DEVICE_STEPS) == 1


def test_progress_bar_keeps_the_total_after_a_resume(capsys):
    bar = train._progress(1500, 1048, True)
    for _ in range(120):  # 4 envs per iteration: the last one passes the total
        bar.update(train._bar_steps(bar, 4, 1500))
    bar.close()
    err = capsys.readouterr().err
    assert "1048/1500" in err and "1500/1500" in err and "1528" not in err  # not "1528step", without a total


def test_ctrl_c_while_starting_up_is_one_line(tmp_path, monkeypatch, capsys):
    def interrupted_build(config, **_):  # Ctrl-C while the Trainer builds (before the loop's handler is set)
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "Trainer", interrupted_build)
    assert train.main(TINY + ["--log-dir", str(tmp_path / "run")]) == 130
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("interrupted outside the training loop (starting up or saving)")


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

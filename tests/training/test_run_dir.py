"""The log dir (`training.run_dir`): a new run or `--resume` (the saved config, its checks), the lock of a live
run, and the fallback past a damaged newest checkpoint."""

import contextlib
import dataclasses
import io
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax.training import evaluate
from mopa_jax.training import run_dir
from mopa_jax.training import train
from mopa_jax.training.metrics import Counters
from mopa_jax.training.train_config import resolve_config
from tests.training.test_checkpoint import damage
from tests.training.tiny import TINY, _rows, _status_steps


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
    assert capsys.readouterr().err.strip() == (f"error: log dir {afile} is a file, not a directory; "
                                               f"choose another --log-dir")
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert train.main(["--log-dir", str(locked / "run")]) == 2
        assert f"cannot create or write the log dir {locked / 'run'}: Permission denied" in capsys.readouterr().err


def _saved_run(tmp_path, *flags, steps=None) -> Path:
    """A log dir as a TINY MoPA-SAC run leaves it (config.json, and a checkpoint at env step `steps`), built
    without compiling anything: the checkpoint's arrays are a stand-in."""
    log_dir = tmp_path / "run"
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir), *flags]))
    if steps is not None:
        meta = {"counters": Counters(env_steps=steps).to_dict(), "config": json.loads(config.to_json())}
        ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    return log_dir


def test_resume_takes_the_saved_config_and_only_the_flags_given(tmp_path):
    log_dir = _saved_run(tmp_path)
    saved = resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir)])
    alone = resolve_config(["--log-dir", str(log_dir), "--resume"])
    assert alone == dataclasses.replace(saved, resume=True)
    more = resolve_config(["--log-dir", str(log_dir), "--resume", "--total-steps", "2000", "--critic-lr", "1e-3",
                           "--omega", "0.5", "--progress", "--num-envs", "4",  # --num-envs as saved: accepted
                           "--status-interval-s", "5"])
    assert more == dataclasses.replace(saved, resume=True, total_steps=2000, progress=True, status_interval_s=5.0,
                                       sac=dataclasses.replace(saved.sac, critic_lr=1e-3),
                                       preset=saved.preset.replace(omega=0.5))
    # The full first command plus --resume (the old way) gives the same config.
    assert resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir), "--resume"]) == alone


@pytest.mark.parametrize("flags, named", [
    (["--num-envs", "8"], "--num-envs 8 (it has --num-envs 4)"),
    (["--replay-capacity", "50000"], "--replay-capacity 50000 (it has --replay-capacity 20000)"),
    (["--hidden", "32", "32"], "--hidden 32 32 (it has --hidden 256 256)"),
    (["--algo", "sac"], "--algo sac (it has --algo mopa_sac)"),
    (["--no-critic-layer-norm"], "--no-critic-layer-norm (it has --critic-layer-norm)"),
    (["--env", "sawyer_lift"], "--env sawyer_lift (it has --env reach2d)"),
    (["--batch-size", "128", "--reuse-m", "3"], "--reuse-m 3 (it has --reuse-m 15), --batch-size 128 (it has "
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
    meta = {"counters": Counters(env_steps=800).to_dict(), "config": json.loads((log_dir / "config.json").read_text())}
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


INTRUDER = """
import sys
from mopa_jax.training import train
log_dir = sys.argv[1]
print("resume", train.main(["--log-dir", log_dir, "--resume"]), flush=True)
print("fresh", train.main(["--log-dir", log_dir, "--env", "reach2d"]), flush=True)
"""


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A 1200-step SAC run (TINY shapes) with checkpoints at env steps 400, 800 and 1200, of which it keeps the last
    two (`--keep-checkpoints` 2, the default). Right after its first save, with the run live, another process
    tries `--resume` and a fresh run in its log dir (the trainer waits for it). Returns the log dir, the run's
    exit code and output, and the intruder's."""
    log_dir = tmp_path_factory.mktemp("live") / "run"
    real_save, intruder = ckpt_lib.save, {}

    def save_then_intrude(directory, tree, meta=None, keep=2):
        result = real_save(directory, tree, meta, keep)
        if not intruder and Path(directory).name == "checkpoint":
            env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(Path(__file__).resolve().parents[2]))
            intruder["proc"] = subprocess.run([sys.executable, "-c", INTRUDER, str(log_dir)], env=env,
                                              capture_output=True, text=True, timeout=300)
        return result

    err, out = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        patch.setattr(ckpt_lib, "save", save_then_intrude)
        rc = train.main(TINY + ["--algo", "sac", "--total-steps", "1200", "--log-dir", str(log_dir)])
    return log_dir, rc, out.getvalue() + err.getvalue(), intruder["proc"]


def test_a_live_run_has_one_owner_and_finishes_unharmed(live_run):
    log_dir, rc, output, intruder = live_run
    owner = rf"the trainer of PID {os.getpid()} on host {re.escape(socket.gethostname())} \(since [^)]+\)"
    refused = rf"error: log dir {re.escape(str(log_dir))} is in use by {owner}, which holds " \
              rf"{re.escape(str(log_dir / run_dir.LOCK_FILE))}; wait for it to finish or stop it, or choose another " \
              rf"--log-dir"
    assert intruder.returncode == 0, intruder.stderr[-3000:]
    assert intruder.stdout.split() == ["resume", "2", "fresh", "2"]  # the exit code of the other refusals
    assert re.fullmatch(rf"{refused}\n{refused}\n", intruder.stderr), intruder.stderr
    # The live run went on: every row and checkpoint, the last two checkpoints kept, the lock released.
    assert rc == 0, output[-3000:]
    assert "Traceback" not in output and "done: 1200 env steps" in output
    assert [int(r["env_steps"]) for r in _rows(log_dir)] == [400, 800, 1200]
    assert [m["counters"]["env_steps"] for _, m in ckpt_lib.list_checkpoints(log_dir / "checkpoint")] == [1200, 800]
    assert not (log_dir / run_dir.LOCK_FILE).exists()


def _copy_run(live_run, tmp_path) -> tuple[Path, Path, Path]:
    """A copy of the live run's log dir: (log dir, newest checkpoint's arrays folder, the previous one's)."""
    log_dir = tmp_path / "run"
    shutil.copytree(live_run[0], log_dir, ignore=shutil.ignore_patterns("tb"))
    (newest, _), (previous, _) = ckpt_lib.list_checkpoints(log_dir / "checkpoint")
    return log_dir, newest, previous


@pytest.mark.parametrize("how, reason", [
    ("flipped", r"file (ocdbt\.process_0/)?d/\w+ fails its crc32c? checksum \(its bytes changed since the save\)"),
    ("no_metadata", "file _METADATA is missing")])
def test_resume_passes_over_a_damaged_newest_checkpoint_in_one_line(live_run, tmp_path, capfd, how, reason):
    """4,000 bytes flipped in each array data file of the newest checkpoint, or its `_METADATA` deleted: the resume
    goes on from the previous checkpoint (env step 800: its counters, so its first status line is at 804), with one
    line naming the damaged one, why, and the 400 env steps lost."""
    log_dir, newest, previous = _copy_run(live_run, tmp_path)
    damage(newest, how)
    rc = train.main(["--log-dir", str(log_dir), "--resume", "--total-steps", "1204"])
    out, err = capfd.readouterr()
    assert rc == 0, err[-3000:]
    assert "Traceback" not in out + err
    [warning] = [line for line in err.splitlines() if line.startswith("warning:")]
    assert re.fullmatch(rf"warning: --resume: skipped the checkpoint of env step 1200: cannot read "
                        rf"{re.escape(str(newest))}: {reason}; resuming from the previous checkpoint "
                        rf"{re.escape(str(previous))} \(env step 800\) \(400 env steps lost\)", warning), warning
    assert _status_steps(out, 1204)[0] == 804
    assert ckpt_lib.read_meta(log_dir / "checkpoint")["counters"]["env_steps"] == 1204


def test_resume_ignores_a_save_interrupted_before_meta_json_moved(live_run, tmp_path, capfd):
    """A later save cut off after its arrays were written (here: a copy of the newest, its data files then cut to
    half), before meta.json named it: the resume reads the checkpoint meta.json names (env step 1200), says
    nothing about the orphan, and its next save removes it."""
    log_dir, newest, _ = _copy_run(live_run, tmp_path)
    orphan = newest.with_name(f"arrays-{int(newest.name.split('-')[1]) + 1}")
    shutil.copytree(newest, orphan)
    damage(orphan, "truncated")
    rc = train.main(["--log-dir", str(log_dir), "--resume", "--total-steps", "1204"])
    out, err = capfd.readouterr()
    assert rc == 0, err[-3000:]
    assert "Traceback" not in out + err and "warning:" not in err
    assert _status_steps(out, 1204)[0] == 1204
    assert not orphan.exists()
    assert [m["counters"]["env_steps"] for _, m in ckpt_lib.list_checkpoints(log_dir / "checkpoint")] == [1204, 1200]


def test_evaluate_falls_back_too_and_no_readable_checkpoint_is_one_error_line(live_run, tmp_path, capfd):
    """`evaluate` on the newest damaged evaluates the previous one with one line; with every checkpoint damaged
    `--resume` fails with one error line (exit code 1) and `evaluate` with one (its exit code 2), no traceback."""
    log_dir, newest, previous = _copy_run(live_run, tmp_path)
    damage(newest, "flipped")
    assert evaluate.main(["--checkpoint", str(log_dir), "--episodes", "2"]) == 0
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and out.startswith("success_rate")
    [warning] = [line for line in err.splitlines() if line.startswith("warning:")]
    assert warning.startswith(f"warning: evaluate: skipped the checkpoint of env step 1200: cannot read {newest}: ")
    assert warning.endswith(f"; evaluating the previous checkpoint {previous} (env step 800) (400 env steps older)")
    damage(previous, "flipped")
    assert train.main(["--log-dir", str(log_dir), "--resume", "--total-steps", "1204"]) == 1
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    [error] = [line for line in err.splitlines() if line.startswith("error")]
    assert error.startswith(f"error: --resume: no readable checkpoint in {log_dir / 'checkpoint'}: cannot read "
                            f"{newest}: file ") and f"; cannot read {previous}: file " in error
    assert err.splitlines()[-1] == error and "checksum" in error
    assert evaluate.main(["--checkpoint", str(log_dir), "--episodes", "2"]) == 2
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and err.count("\n") == 1
    assert err.startswith(f"error: cannot load the checkpoint in {log_dir / 'checkpoint'}: CheckpointError: no "
                          f"readable checkpoint in ")


def test_a_stale_lock_of_a_gone_trainer_is_taken_over_with_one_line(tmp_path, capsys):
    """What a killed trainer leaves: its lock file naming it, unlocked (the kernel drops the lock of a dead
    process). The next run takes it over and says so; it then names this process, and `release` removes it."""
    log_dir = _saved_run(tmp_path, steps=400)
    run_dir.release(log_dir)
    gone = {"pid": 4194305, "host": "gpu-7", "since": "2026-12-24T01:02:03"}  # a PID above Linux's maximum
    (log_dir / run_dir.LOCK_FILE).write_text(json.dumps(gone))
    capsys.readouterr()
    run_dir.prepare_log_dir(resolve_config(["--log-dir", str(log_dir), "--resume"]))
    assert capsys.readouterr().err == (f"log dir {log_dir}: taking over the lock of the trainer of PID 4194305 on "
                                       f"host gpu-7 (since 2026-12-24T01:02:03): it is gone without releasing it "
                                       f"(killed?)\n")
    assert json.loads((log_dir / run_dir.LOCK_FILE).read_text())["pid"] == os.getpid()
    run_dir.release(log_dir)
    assert not (log_dir / run_dir.LOCK_FILE).exists()

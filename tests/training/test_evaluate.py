"""`python -m mopa_jax.evaluate` on a tiny reach2d MoPA-SAC run (real MJX, real OMPL pool; `tiny_run` in conftest)."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from mopa_jax import plot

from mopa_jax.training import evaluate, train
from tests.training.tiny import TINY, _cwd

# imageio-ffmpeg starts ffmpeg through subprocess (fork + exec), which JAX's fork hook warns about.
pytestmark = pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")


def _skip_without_gl(text: str) -> None:
    if "video skipped" in text or "eval videos skipped" in text:
        pytest.skip(f"no headless OpenGL backend: {text.strip().splitlines()[-1]}")


def test_evaluate_prints_the_metrics_and_writes_an_mp4(tiny_run, tmp_path, capsys):
    out = tmp_path / "eval.mp4"
    with _cwd(tmp_path):  # both paths relative to the working directory, as a user types them
        rc = evaluate.main(["--checkpoint", os.path.relpath(tiny_run, tmp_path), "--episodes", "2", "--video",
                            "eval.mp4", "--width", "160", "--height", "120", "--planner-workers", "1"])
    text = capsys.readouterr()
    assert rc == 0, text.err
    for key in ("success_rate", "return", "contact_force", "episode_length", "mp_fraction"):
        line = next(ln for ln in text.out.splitlines() if ln.startswith(key))
        assert float(line.split()[1]) == float(line.split()[1])  # a number, not nan
    _skip_without_gl(text.out)
    assert out.exists() and out.stat().st_size > 1000
    import imageio.v2 as imageio

    frames = imageio.mimread(out, memtest=False)
    assert len(frames) > 1 and frames[0].shape == (120, 160, 3)


def test_evaluate_accepts_the_checkpoint_folder_and_uses_the_planner(tiny_run):
    metrics = evaluate.evaluate(tiny_run / "checkpoint", episodes=1, planner_workers=1, log=lambda _: None)
    assert metrics["episodes"] == 1 and 0.0 <= metrics["success_rate"] <= 1.0
    assert 0.0 <= metrics["mp_fraction"] <= 1.0 and metrics["episode_length"] > 0
    # Contact-budget overflows of the evaluation's env steps (issue 27): counted, at most one per env step.
    assert 0 <= metrics["eval_contact_overflow_steps"] <= metrics["episode_length"] * metrics["episodes"] * 16
    assert metrics["video"] is None


def test_evaluate_rejects_bad_checkpoints(tiny_run, tmp_path, capsys):
    assert evaluate.main(["--checkpoint", str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert evaluate.main(["--checkpoint", str(tmp_path / "empty")]) == 2
    assert "no config.json" in capsys.readouterr().err
    no_ckpt = tmp_path / "no_ckpt"
    no_ckpt.mkdir()
    shutil.copy(tiny_run / "config.json", no_ckpt / "config.json")
    assert evaluate.main(["--checkpoint", str(no_ckpt)]) == 2
    assert "has no checkpoint" in capsys.readouterr().err
    broken = tmp_path / "broken"
    shutil.copytree(tiny_run, broken, ignore=shutil.ignore_patterns("tb", "videos"))
    (broken / "checkpoint" / "arrays.npz").write_bytes(b"not a zip file")
    assert evaluate.main(["--checkpoint", str(broken), "--planner-workers", "1"]) == 2
    assert "cannot load the checkpoint" in capsys.readouterr().err
    (broken / "config.json").write_text("{not json")
    assert evaluate.main(["--checkpoint", str(broken)]) == 2
    assert "not a valid training config" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(tiny_run), "--episodes", "0"]) == 2


def test_a_relative_log_dir_is_recorded_absolute_and_the_run_plots_from_relative_paths(tiny_run, tmp_path, capsys):
    assert json.loads((tiny_run / "config.json").read_text())["log_dir"] == str(tiny_run)
    with _cwd(tiny_run.parent):
        assert plot.main(["run", "--out", "curves/success.png"]) == 0
    assert capsys.readouterr().out.strip() == str(tiny_run.parent / "curves" / "success.png")
    assert (tiny_run.parent / "curves" / "success.png").stat().st_size > 1000


def test_load_agent_reads_the_agent_alone(tiny_run):
    """`evaluate.load_agent` restores the agent without the replay: a config whose replay has another capacity
    (another shape of every replay array) loads the run's agent, the same arrays as the full checkpoint's."""
    import jax
    import numpy as np

    from mopa_jax.training import checkpoint as ckpt_lib
    from mopa_jax.training.train_config import resolve_config

    ckpt_dir = tiny_run / "checkpoint"
    other = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--replay-capacity", "30000",
                                                 "--log-dir", "unused"]), planner_pool=False).device_steps
    agent, meta = evaluate.load_agent(other, ckpt_dir)
    assert meta["counters"]["env_steps"] >= 400
    with pytest.raises(ckpt_lib.CheckpointError, match="replay"):  # the whole tree of this config does not fit
        ckpt_lib.load(ckpt_dir, {train.AGENT_KEY: jax.eval_shape(other.init_agent, jax.random.PRNGKey(0)),
                                 "replay": jax.eval_shape(other.init_replay), "key": jax.random.PRNGKey(0)})
    same = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--log-dir", "unused"]),
                         planner_pool=False).device_steps
    template = {train.AGENT_KEY: jax.eval_shape(same.init_agent, jax.random.PRNGKey(0)),
                "replay": jax.eval_shape(same.init_replay), "key": jax.random.PRNGKey(0)}
    want = ckpt_lib.load(ckpt_dir, template)["tree"][train.AGENT_KEY]
    for a, b in zip(jax.tree.leaves(agent), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

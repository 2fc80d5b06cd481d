"""MJX's missing-warp notice stays out of our output (mopa_jax.quiet_imports), other output does not."""

from __future__ import annotations

import subprocess
import sys

from mopa_jax import quiet_imports


def test_only_the_notices_of_a_missing_warp_are_dropped():
    noise = ("Failed to import warp: No module named 'warp'\n"
             "Failed to import mujoco_warp: No module named 'warp'\n"
             "Failed to import mujoco_warp: No module named 'mujoco_warp.foo'\n")
    kept = ("Failed to import warp: CUDA driver version is insufficient\n"  # an installed but broken warp
            "Failed to import mujoco_warp: No module named 'numpy'\n"       # another missing module
            "something else\n")
    assert quiet_imports.drop_notices(noise + kept) == kept
    assert quiet_imports.drop_notices("") == ""


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def test_importing_mjx_through_mopa_jax_prints_nothing_and_keeps_the_module_working():
    done = _run("import mopa_jax.envs, mujoco.mjx.warp as w; from mujoco import mjx; "
                "print('warp installed', w.WARP_INSTALLED, callable(mjx.put_model))")
    assert done.returncode == 0, done.stderr
    assert done.stdout == f"warp installed {_warp_installed()} True\n"
    assert "Failed to import" not in done.stderr
    # Without the hook the same import prints the notices (so the check above can fail).
    bare = _run("from mujoco import mjx")
    if not _warp_installed():
        assert "Failed to import warp" in bare.stdout


_TRAINER_START = """
from mopa_jax import envs
from mopa_jax.training import train  # as `python -m mopa_jax.train`: each spawned worker imports this main module too
from mopa_jax.training.planner_link import start_pool
from mopa_jax.training.train_config import resolve_config

if __name__ == "__main__":
    cfg = resolve_config(["--env", "push2d", "--planner-workers", "2"])
    pool = start_pool(cfg, envs.make("push2d"))
    pool.wait_ready(timeout=240)
    print("ready", len(pool.worker_pids))
    pool.close()
"""


def test_planner_workers_and_the_trainer_start_quietly(tmp_path):
    """The trainer's first lines: its main module, the env and a two-worker planner pool (each spawned worker
    imports the main module again, and with it MJX)."""
    script = tmp_path / "start.py"
    script.write_text(_TRAINER_START)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines()[-1] == "ready 2"
    assert "Failed to import" not in done.stdout + done.stderr


def _warp_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("warp") is not None

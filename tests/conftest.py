"""Shared pytest set-up: CPU-only JAX with a persistent compilation cache (MJX compiles are slow on CPU)."""

import os
import pathlib
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import mopa_jax  # noqa: E402,F401  (first: adds the XLA:CPU fusion-emitter flag, see mopa_jax/__init__.py)
import jax  # noqa: E402

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# pytest-xdist groups (`--dist loadgroup`, pyproject.toml): tests that compile or reuse the same MJX programs
# run on one worker, so a program is compiled once and then served by the session fixtures and the persistent
# cache; everything else is spread over the workers.
_PLANAR_FAMILY = {"test_train.py", "test_algos.py", "test_collect.py", "test_programs.py", "test_run_dir.py",
                  "test_evaluate.py", "test_evaluator.py", "test_video.py", "test_benchmarks.py",
                  "test_push2d.py", "test_registry.py", "test_gym.py"}
_SAWYER_FAMILY = {"test_sawyer_tasks.py", "test_lean.py", "test_plan_following.py"}


def xdist_group(item) -> str | None:
    """"sawyer" for tests that step a Sawyer task in MJX, "planar" for the 2D tasks' env tests and the trainer
    tests (their tiny runs are on reach2d)."""
    name = item.path.name
    sawyer = "sawyer" in item.nodeid or "lift_trainer" in getattr(item, "fixturenames", ())
    if name in _SAWYER_FAMILY or (name in _PLANAR_FAMILY and sawyer):
        return "sawyer"
    if name in _PLANAR_FAMILY:
        return "planar"
    return None


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        group = xdist_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))


# Profiling aid: MOPA_COMPILE_LOG=DIR writes every trace / lowering / XLA compile over 0.2 s, with the test
# that caused it, to DIR/<worker>.tsv (tab-separated: test, event, function, seconds), and each test's start
# and end (test, "start" / "end", "-", Unix time).
_COMPILE_LOG = os.environ.get("MOPA_COMPILE_LOG")
_current_test = ["(collection)"]


def _log(event: str, function: str, value: str) -> None:
    if _COMPILE_LOG:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        with open(pathlib.Path(_COMPILE_LOG) / f"{worker}.tsv", "a") as f:
            f.write(f"{_current_test[0]}\t{event}\t{function}\t{value}\n")


if _COMPILE_LOG:
    def _on_duration(event: str, duration: float, **kwargs) -> None:
        if duration >= 0.2 and "fun_name" in kwargs:
            _log(event.rsplit("/", 1)[-1], kwargs["fun_name"], f"{duration:.2f}")

    pathlib.Path(_COMPILE_LOG).mkdir(parents=True, exist_ok=True)
    jax.monitoring.register_event_duration_secs_listener(_on_duration)


def pytest_runtest_setup(item):
    _current_test[0] = item.nodeid
    _log("start", "-", f"{time.time():.1f}")


def pytest_runtest_teardown(item):
    _log("end", "-", f"{time.time():.1f}")

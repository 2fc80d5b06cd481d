"""`import mopa_jax` hands XLA only flags that the installed jaxlib knows (XLA 0.11+ aborts on unknown ones)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import mopa_jax
from mopa_jax import XLA_CPU_FLAG, installed_jaxlib_version, xla_cpu_flags

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("version, expected", [
    ("0.4.38", (XLA_CPU_FLAG,)),
    ("0.10.2", (XLA_CPU_FLAG,)),
    ("0.10.0.dev20260101", (XLA_CPU_FLAG,)),
    ("0.11.0", ()),
    ("0.11.2", ()),
    ("0.12.0.1", ()),
    ("0.12.1", ()),
    ("1.0.0", ()),
    (None, ()),
])
def test_the_fusion_emitter_flag_goes_only_to_jaxlib_below_0_11(version, expected):
    assert xla_cpu_flags(version) == expected


def test_version_parsing_keeps_the_leading_numeric_fields():
    assert mopa_jax._version_tuple("0.12.0.1") == (0, 12, 0, 1)
    assert mopa_jax._version_tuple("0.11.0rc1") == (0, 11, 0)
    assert mopa_jax._version_tuple("0.11.0.dev2026") == (0, 11, 0)


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MOPA_JAX_KEEP_XLA_FLAGS")}
    base.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), **env)
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=base, capture_output=True, text=True,
                          timeout=120)


JIT_AFTER_IMPORT = """
import os, mopa_jax, jax, jax.numpy as jnp
print(repr(os.environ.get("XLA_FLAGS", "")))
print(float(jax.jit(lambda x: jnp.sin(x) * 2.0)(1.0)))
"""


def test_jax_work_after_import_succeeds_with_the_installed_jaxlib():
    proc = _python(JIT_AFTER_IMPORT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    flags, value = proc.stdout.splitlines()[-2:]
    assert eval(flags) == " ".join(xla_cpu_flags(installed_jaxlib_version()))
    assert abs(float(value) - 1.682941969) < 1e-5


def test_user_flags_are_kept_and_nothing_is_added_twice():
    proc = _python(JIT_AFTER_IMPORT, XLA_FLAGS=f"--xla_force_host_platform_device_count=2 {XLA_CPU_FLAG}"
                   if xla_cpu_flags(installed_jaxlib_version()) else "--xla_force_host_platform_device_count=2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    flags = eval(proc.stdout.splitlines()[-2])
    assert flags.startswith("--xla_force_host_platform_device_count=2")
    assert flags.count("xla_cpu_use_fusion_emitters") == len(xla_cpu_flags(installed_jaxlib_version()))


def test_keep_xla_flags_leaves_the_environment_alone():
    proc = _python(JIT_AFTER_IMPORT, MOPA_JAX_KEEP_XLA_FLAGS="1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert eval(proc.stdout.splitlines()[-2]) == ""


NEWEST_PYTHON = os.environ.get("MOPA_JAX_NEWEST_PYTHON")


@pytest.mark.skipif(not NEWEST_PYTHON, reason="MOPA_JAX_NEWEST_PYTHON names no second interpreter (.ci/run sets it)")
def test_import_and_one_jitted_env_step_on_the_newest_jax():
    """On the second interpreter (.ci/run: Python 3.12, newest jax) the package imports and steps push2d."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MOPA_JAX_KEEP_XLA_FLAGS", "PYTHONPATH")}
    # LLVM at -O0: the smoke check runs its two programs once, so the compile is what costs (-O0 halves it).
    proc = subprocess.run([NEWEST_PYTHON, str(ROOT / ".ci" / "newest_jax_smoke.py")], cwd=ROOT,
                          env=dict(env, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_backend_optimization_level=0"),
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "newest-jax smoke check passed" in proc.stdout

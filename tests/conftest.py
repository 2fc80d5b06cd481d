"""Shared pytest set-up: CPU-only JAX with a persistent compilation cache (MJX compiles are slow on CPU)."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import mopa_jax  # noqa: E402,F401  (first: adds the XLA:CPU fusion-emitter flag, see mopa_jax/__init__.py)
import jax  # noqa: E402

_CACHE = pathlib.Path(__file__).resolve().parent.parent / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

"""mopa_jax: Motion Planner Augmented RL (Yamada et al., CoRL 2020) on JAX + MuJoCo MJX.

Importing the package before JAX initialises its backends adds `--xla_cpu_use_fusion_emitters=false` to
`XLA_FLAGS`: XLA:CPU's fusion emitters turn MJX's many-operand concatenates into very slow kernels (measured
on a 2-core machine: the first Sawyer Lift batch step did not finish compiling and running in 5 minutes with
them; 99 s compile and 2.6 env steps/s at batch 4 without). The flag is XLA:CPU's only, so GPU kernels are
unaffected. Set `MOPA_JAX_KEEP_XLA_FLAGS=1` to leave `XLA_FLAGS` alone.
"""

from __future__ import annotations

import os as _os

__version__ = "0.1.0"

XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _add_xla_cpu_flag() -> None:
    flags = _os.environ.get("XLA_FLAGS", "")
    if _os.environ.get("MOPA_JAX_KEEP_XLA_FLAGS") or "xla_cpu_use_fusion_emitters" in flags:
        return
    _os.environ["XLA_FLAGS"] = (flags + " " + XLA_CPU_FLAG).strip()


_add_xla_cpu_flag()


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache (MJX step compiles take minutes on CPU, ~1 min on GPU).

    `path` defaults to `$MOPA_JAX_CACHE_DIR` or `~/.cache/mopa_jax/jax`; a cache directory configured
    already (e.g. by the tests) is kept. Returns the directory in use.
    """
    import jax

    if jax.config.jax_compilation_cache_dir and path is None:
        return jax.config.jax_compilation_cache_dir
    path = path or _os.environ.get("MOPA_JAX_CACHE_DIR") or _os.path.expanduser("~/.cache/mopa_jax/jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path

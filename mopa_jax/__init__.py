"""mopa_jax: Motion Planner Augmented RL (Yamada et al., CoRL 2020) on JAX + MuJoCo MJX.

Importing the package before JAX initialises its backends adds the XLA:CPU flags that `xla_cpu_flags`
picks for the installed jaxlib to `XLA_FLAGS`. On jaxlib < 0.11 that is
`--xla_cpu_use_fusion_emitters=false`: XLA:CPU's fusion emitters turned MJX's many-operand concatenates into
very slow kernels (measured on a 2-core machine: the first Sawyer Lift batch step did not finish compiling
and running in 5 minutes with them; 99 s compile and 2.6 env steps/s at batch 4 without). XLA retired the
legacy emitter and the flag with it (jaxlib 0.11), and XLA 0.11+ aborts the process on a flag it does not
know, so on newer jaxlib nothing is added. The flags are XLA:CPU's only, so GPU kernels are unaffected.
Set `MOPA_JAX_KEEP_XLA_FLAGS=1` to leave `XLA_FLAGS` alone.

It also filters MJX's notice that the optional MuJoCo Warp backend is not installed (`quiet_imports`).
"""

from __future__ import annotations

import os as _os
import re as _re

__version__ = "0.1.0"

XLA_CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"
_LAST_JAXLIB_WITH_FLAG = (0, 10)  # XLA's legacy CPU emitter (and the flag) is gone from jaxlib 0.11.0 on


def _version_tuple(version: str) -> tuple[int, ...]:
    """(0, 12, 0, 1) for "0.12.0.1"; leading numeric fields only ("0.11.0.dev2026" -> (0, 11, 0))."""
    parts = []
    for field in version.split("."):
        m = _re.match(r"\d+", field)
        if m is None:
            break
        parts.append(int(m.group()))
        if m.group() != field:
            break
    return tuple(parts)


def xla_cpu_flags(jaxlib_version: str | None) -> tuple[str, ...]:
    """The XLA:CPU flags mopa_jax adds for jaxlib `jaxlib_version` (None: jaxlib not installed -> none)."""
    if jaxlib_version is None or _version_tuple(jaxlib_version)[:2] > _LAST_JAXLIB_WITH_FLAG:
        return ()
    return (XLA_CPU_FLAG,)


def installed_jaxlib_version() -> str | None:
    """The installed jaxlib's version, read from its metadata without importing it (None if absent)."""
    from importlib import metadata

    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return None


def _add_xla_cpu_flags() -> None:
    flags = _os.environ.get("XLA_FLAGS", "")
    if _os.environ.get("MOPA_JAX_KEEP_XLA_FLAGS"):
        return
    extra = [f for f in xla_cpu_flags(installed_jaxlib_version()) if f.split("=")[0] not in flags]
    if extra:
        _os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()


_add_xla_cpu_flags()

from mopa_jax import quiet_imports as _quiet_imports  # noqa: E402  (after the XLA flags, before any MJX import)

_quiet_imports.install()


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

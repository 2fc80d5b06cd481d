"""Child processes that need no accelerator keep JAX on the CPU.

The planner pool's workers (`planner.pool`) and the CPU peer's (`benchmarks/cpu_peer.py`) are 'spawn' processes:
a fresh interpreter that re-imports the parent's main module (`python -m mopa_jax.train` imports JAX) and then the
target's module before the target runs, so JAX may be imported, and on a GPU machine may take GPU memory on its
first use, before any code of the worker could say otherwise. A spawned child starts with the parent's environment
as it is at `Process.start()`, so `cpu_only_children` sets `JAX_PLATFORMS=cpu` there for the block that starts
them: JAX reads it when it is imported and then never initialises a GPU backend in the child. The parent's own
JAX is untouched (it read its platforms when it was imported; the variable is restored after the block).
"""

from __future__ import annotations

import contextlib
import os
import threading
from typing import Iterator

JAX_PLATFORMS = "JAX_PLATFORMS"
_ENV_LOCK = threading.Lock()  # the pool starts workers from its dispatcher thread too


@contextlib.contextmanager
def cpu_only_children() -> Iterator[None]:
    """Processes started inside the block (spawn / forkserver) see `JAX_PLATFORMS=cpu`; the parent's value is
    restored after it."""
    with _ENV_LOCK:
        old = os.environ.get(JAX_PLATFORMS)
        os.environ[JAX_PLATFORMS] = "cpu"
        try:
            yield
        finally:
            if old is None:
                del os.environ[JAX_PLATFORMS]
            else:
                os.environ[JAX_PLATFORMS] = old

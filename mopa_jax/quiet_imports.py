"""Keep MuJoCo's optional-backend import notice out of our output, in one place.

`mujoco/mjx/warp/__init__.py` (MJX's optional MuJoCo Warp backend) tries `import warp` and prints
"Failed to import warp: No module named 'warp'" and the same for mujoco_warp with a bare `print` when the
`warp-lang` package is absent: in every process that imports `mujoco.mjx` (the trainer, each planner
worker, evaluate). `install()` puts an import hook in front of that one module which filters exactly those
notices of a *missing* module from its stdout; anything else it prints, a warp that is installed but fails
to load included, still reaches stdout, and exceptions propagate unchanged.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import re
import sys
from typing import Any

MODULE = "mujoco.mjx.warp"
# The notices of an absent optional package (ModuleNotFoundError), not those of a broken install.
NOTICE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named '(warp|mujoco_warp)[\w.]*'$")


def drop_notices(text: str) -> str:
    """`text` without its lines that are a missing-warp notice (`NOTICE`)."""
    return "".join(line for line in text.splitlines(keepends=True) if not NOTICE.match(line.rstrip("\r\n")))


class _FilteredLoader(importlib.abc.Loader):
    """Runs `loader`'s module with stdout captured, then writes what it printed less the notices."""

    def __init__(self, loader: importlib.abc.Loader):
        self._loader = loader

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> Any:
        return self._loader.create_module(spec)

    def exec_module(self, module: Any) -> None:
        buffer = io.StringIO()
        try:
            with contextlib.redirect_stdout(buffer):
                self._loader.exec_module(module)
        finally:
            sys.stdout.write(drop_notices(buffer.getvalue()))

    def __getattr__(self, name: str) -> Any:  # resource readers and the like: the real loader's
        return getattr(self._loader, name)


class _Finder(importlib.abc.MetaPathFinder):
    """Finds `MODULE` through the other finders and wraps its loader in `_FilteredLoader`."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        if name != MODULE:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _FilteredLoader(spec.loader)
                return spec
        return None


def install() -> None:
    """Put the hook first on `sys.meta_path` (once per process; a no-op if `MODULE` is imported already)."""
    if MODULE in sys.modules or any(isinstance(f, _Finder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _Finder())

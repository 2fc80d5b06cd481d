"""Paths a user types, made absolute once at the edge (CLI flags, public functions).

orbax-checkpoint refuses relative paths, and a relative path means another folder once the working directory
changes (a `--resume` from elsewhere, a planner worker), so the package keeps absolute paths inside.
"""

from __future__ import annotations

import os
from pathlib import Path


def absolute(path: str | os.PathLike) -> Path:
    """`path` with `~` expanded, relative to the current working directory; symbolic links are kept as given."""
    text = os.fspath(path)
    if not text:
        raise ValueError("empty path")
    return Path(os.path.abspath(os.path.expanduser(text)))

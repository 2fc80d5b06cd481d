"""A planner path as the collector and the Gymnasium wrapper execute it (numpy only: importing it loads no OMPL).

A path longer than the path buffer is cut to the buffer or fails (the caller decides which); a failed plan (one
row: no motion) becomes the hold [start, start], one env step that holds the joints (`mopa_jax.rollout`'s
docstring says how that differs from the original).
"""

from __future__ import annotations

import numpy as np


def fit_path(path: np.ndarray, max_len: int | None, cut: bool) -> tuple[np.ndarray, bool, bool]:
    """A planner path (H + 1, dof) as the collector executes it: `(path, too_long, failed)`.

    A path of more than `max_len` waypoints (None: no limit) is `too_long`: cut to `max_len` if `cut`, else
    failed. A failed path (one row: no plan) becomes the hold [start, start]. The result has at least 2 rows.
    """
    too_long = max_len is not None and len(path) > max_len + 1
    if too_long:
        path = path[: max_len + 1] if cut else path[:1]
    failed = len(path) < 2
    if failed:  # hold the start for one env step
        path = np.concatenate([path[:1], path[:1]], axis=0)
    return path, too_long, failed

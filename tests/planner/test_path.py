"""`planner.path.fit_path`: a planner path cut to the path buffer, failed, or held, with fixed numbers."""

import numpy as np

from mopa_jax.planner.path import fit_path


def test_fit_path():
    path = np.arange(12, dtype=np.float64).reshape(6, 2)  # 5 waypoints
    out, long, failed = fit_path(path, 5, cut=False)
    assert out is path and not long and not failed
    out, long, failed = fit_path(path, 3, cut=True)
    assert long and not failed and out.tolist() == path[:4].tolist()
    out, long, failed = fit_path(path, 3, cut=False)
    assert long and failed and out.tolist() == [[0, 1], [0, 1]]
    out, long, failed = fit_path(path[:1], None, cut=False)
    assert not long and failed and out.tolist() == [[0, 1], [0, 1]]
    out, long, failed = fit_path(path, None, cut=False)
    assert out is path and not long and not failed

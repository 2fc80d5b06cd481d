"""Host-side motion planning for MoPA (paper Sec. 3.5): collision checks, MotionPlanner, PlannerPool.

Nothing here imports JAX: worker processes rebuild a CPU MuJoCo model from the task's `PlannerSpec`.
Names are imported lazily, so `from mopa_jax.planner.spec import PlannerSpec` (done by every env) does
not load OMPL.
"""

from __future__ import annotations

import importlib

from mopa_jax.planner.spec import AttachedObject, PlannerSpec

_LAZY = {
    "CollisionChecker": "mopa_jax.planner.collision",
    "ALGORITHMS": "mopa_jax.planner.planner",
    "INVALID_TARGET_CHOICES": "mopa_jax.planner.planner",
    "MotionPlanner": "mopa_jax.planner.planner",
    "PlanResult": "mopa_jax.planner.planner",
    "PlanStatus": "mopa_jax.planner.planner",
    "failed_result": "mopa_jax.planner.planner",
    "request_seed": "mopa_jax.planner.planner",
    "resample_path": "mopa_jax.planner.planner",
    "PlannerPool": "mopa_jax.planner.pool",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'mopa_jax.planner' has no attribute {name!r}")


__all__ = ["AttachedObject", "PlannerSpec", *_LAZY]

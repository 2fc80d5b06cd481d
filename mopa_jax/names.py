"""MuJoCo name -> id lookup with an error that names what is missing (the one used by the envs and the planner)."""

from __future__ import annotations

import mujoco


def name_id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    """Id of the object of type `obj` named `name` in `model`; a ValueError naming it if there is none."""
    idx = mujoco.mj_name2id(model, obj, name)
    if idx < 0:
        raise ValueError(f"no {obj.name.removeprefix('mjOBJ_').lower()} named {name!r} in the model")
    return int(idx)

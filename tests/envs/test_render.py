"""Offscreen rendering (mopa_jax/envs/render.py); skipped with the reason when no headless GL backend exists."""

from __future__ import annotations

import numpy as np
import pytest

from mopa_jax.envs import TASK_NAMES, make
from mopa_jax.envs.render import RenderUnavailable, render


@pytest.mark.parametrize("name", TASK_NAMES)
def test_render_initial_state(name):
    env = make(name)
    qpos = env.mj_model.qpos0.copy()
    if name not in ("push2d", "reach2d"):
        qpos[env.robot_qpos_ids] = env.init_arm_qpos
    try:
        image = render(env, qpos, width=160, height=120)
    except RenderUnavailable as err:
        pytest.skip(f"no headless OpenGL backend: {err}")
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8
    assert image.std() > 5.0  # not a blank frame

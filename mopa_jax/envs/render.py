"""Offscreen RGB rendering of a task state on its CPU twin (headless: EGL, else OSMesa).

`render(env, qpos)` draws the CPU `mujoco.MjModel` of `env` at `qpos` through MuJoCo's own renderer with an
OpenGL context made here, so it works whatever `MUJOCO_GL` the process started with (MuJoCo's `Renderer`
fixes its backend at import time and defaults to GLFW, which needs a display). `MUJOCO_GL=egl|osmesa`
picks the backend; unset, EGL is tried first, then OSMesa (Debian: `libegl1` / `libosmesa6`).

`python -m mopa_jax.envs.render --out docs/` writes the initial state of every task (paper Fig. 3).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import mujoco
import numpy as np

DEFAULT_CAMERA = {"push2d": "top"}  # Sawyer scenes: "frontview"
_BACKENDS = ("egl", "osmesa")


class RenderUnavailable(RuntimeError):
    """No headless OpenGL backend could be started."""


def _gl_context(width: int, height: int):
    wanted = os.environ.get("MUJOCO_GL", "").lower().strip()
    backends = (wanted,) if wanted in _BACKENDS else _BACKENDS
    errors = []
    for backend in backends:
        try:
            if backend == "egl":
                from mujoco.egl import GLContext
            else:
                from mujoco.osmesa import GLContext
            ctx = GLContext(width, height)
            ctx.make_current()
            return ctx
        except Exception as err:  # noqa: BLE001 - report every backend's failure together
            errors.append(f"{backend}: {err!r}")
    raise RenderUnavailable("no headless OpenGL backend (tried " + "; ".join(errors) + ")")


def render(env, qpos: np.ndarray, width: int = 640, height: int = 480, camera: str | None = None) -> np.ndarray:
    """(height, width, 3) uint8 image of `env` at `qpos` (nq,), from `camera` (default: the task's).

    Raises:
      RenderUnavailable: no EGL/OSMesa context could be created.
    """
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(qpos, np.float64)
    mujoco.mj_forward(m, d)
    camera = camera or DEFAULT_CAMERA.get(env.name, "frontview")
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    cam.fixedcamid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam.fixedcamid < 0:
        raise ValueError(f"no camera {camera!r} in {env.name}")
    # The offscreen buffer is sized by the model's visual settings (visual only; no effect on physics).
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    ctx = _gl_context(width, height)
    con = None
    try:
        con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
        scene = mujoco.MjvScene(m, maxgeom=2000)
        mujoco.mjv_updateScene(m, d, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
        viewport = mujoco.MjrRect(0, 0, width, height)
        mujoco.mjr_render(viewport, scene, con)
        rgb = np.empty((height, width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, viewport, con)
    finally:
        if con is not None:
            con.free()
        ctx.free()
    return np.flipud(rgb).copy()


def initial_qpos(env) -> np.ndarray:
    """The noise-free initial state of a task (for pictures)."""
    import jax

    if env.name == "push2d":
        return np.asarray(env.reset(jax.random.PRNGKey(0)).mjx_data.qpos, np.float64)
    qpos = env.mj_model.qpos0.copy()
    qpos[env.robot_qpos_ids] = env.init_arm_qpos
    return qpos


def main(argv: list[str] | None = None) -> None:
    """Write docs/<task>.png for every registered task."""
    from mopa_jax.envs import TASK_NAMES, make

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs"))
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES))
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args(argv)
    import matplotlib.image

    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.tasks:
        env = make(name)
        path = args.out / f"{name}.png"
        matplotlib.image.imsave(path, render(env, initial_qpos(env), args.width, args.height))
        print(f"wrote {path}")


if __name__ == "__main__":
    main()

"""Offscreen RGB rendering of a task state on its CPU twin (headless: EGL, else OSMesa).

`render(env, qpos)` draws the CPU `mujoco.MjModel` of `env` at `qpos` through MuJoCo's own renderer with an
OpenGL context made here, so it works whatever `MUJOCO_GL` the process started with (MuJoCo's `Renderer`
fixes its backend at import time and defaults to GLFW, which needs a display). `MUJOCO_GL=egl|osmesa`
picks the backend; unset, EGL is tried first, then OSMesa (Debian: `libegl1` / `libosmesa6`).
`FrameRenderer` keeps one context for many frames (videos) and can draw a translucent "ghost" of the robot
at other joints (the planned path's goal).

`python -m mopa_jax.envs.render --out docs/` writes the initial state of every task (paper Fig. 3).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import mujoco
import numpy as np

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
    with FrameRenderer(env, width, height, camera) as renderer:
        return renderer.render(qpos)


GHOST_RGBA = (0.2, 0.9, 0.3, 0.35)  # translucent green: the robot at the planned path's goal


class FrameRenderer:
    """An offscreen renderer of one task's CPU model that keeps its GL context (for videos).

    `render(qpos, ghost=...)` draws the scene at `qpos` (nq,) and, if `ghost` (dof,) robot joints is given,
    the robot's geoms once more at those joints in `GHOST_RGBA` (the planned path's goal in MoPA videos).
    Use it as a context manager or call `close()`.

    Raises (at construction):
      RenderUnavailable: no EGL/OSMesa context could be created.
    """

    def __init__(self, env, width: int = 640, height: int = 480, camera: str | None = None):
        m = env.mj_model
        self.env, self.width, self.height = env, width, height
        camera = camera or env.RENDER_CAMERA
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.cam.fixedcamid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self.cam.fixedcamid < 0:
            raise ValueError(f"no camera {camera!r} in {env.name}")
        # The offscreen buffer is sized by the model's visual settings (visual only; no effect on physics).
        m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
        m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        self._data = mujoco.MjData(m)
        self._ghost_data = mujoco.MjData(m)
        self._robot_geoms = {int(g) for g in np.asarray(env.robot_geom_ids)}
        self._ctx = _gl_context(width, height)
        self._con = None
        try:
            self._con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        except Exception:
            self.close()
            raise
        self._scene = mujoco.MjvScene(m, maxgeom=4000)
        self._option = mujoco.MjvOption()
        self._perturb = mujoco.MjvPerturb()
        self._viewport = mujoco.MjrRect(0, 0, width, height)

    def render(self, qpos: np.ndarray, ghost: np.ndarray | None = None) -> np.ndarray:
        """(height, width, 3) uint8 image at `qpos` (nq,), with the robot ghosted at `ghost` (dof,) if given."""
        m, d = self.env.mj_model, self._data
        d.qpos[:] = np.asarray(qpos, np.float64)
        mujoco.mj_forward(m, d)
        self._ctx.make_current()
        mujoco.mjv_updateScene(m, d, self._option, None, self.cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
        if ghost is not None:
            g = self._ghost_data
            g.qpos[:] = d.qpos
            g.qpos[np.asarray(self.env.robot_qpos_ids)] = np.asarray(ghost, np.float64)
            mujoco.mj_kinematics(m, g)
            first = self._scene.ngeom
            mujoco.mjv_addGeoms(m, g, self._option, self._perturb, int(mujoco.mjtCatBit.mjCAT_DYNAMIC), self._scene)
            for i in range(first, self._scene.ngeom):
                geom = self._scene.geoms[i]
                is_robot = geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and geom.objid in self._robot_geoms
                geom.rgba[:] = GHOST_RGBA if is_robot else (0.0, 0.0, 0.0, 0.0)
        mujoco.mjr_render(self._viewport, self._scene, self._con)
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._viewport, self._con)
        return np.flipud(rgb).copy()

    def close(self) -> None:
        """Free the GL resources (idempotent)."""
        if self._con is not None:
            self._con.free()
            self._con = None
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None

    def __enter__(self) -> "FrameRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def initial_qpos(env) -> np.ndarray:
    """The noise-free initial state of a task (for pictures): `Env.initial_qpos`."""
    return env.initial_qpos()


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

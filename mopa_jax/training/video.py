"""Videos of evaluation episodes: record one env of the trainer's batched eval rollout, render, write an MP4.

`EpisodeRecorder` is the `on_step` hook of `evaluator.Evaluator.run`: it keeps, for env `index`, the joint
state (nq,) after every env step of its first episode and, while the env executes a motion-planner path, the
path's last waypoint (the reached goal, drawn as a translucent ghost of the robot). `write_video` renders
the frames offscreen on the CPU twin (`mopa_jax.envs.render.FrameRenderer`, EGL or OSMesa) and writes them
with imageio's ffmpeg writer. The last step of the episode has no frame: the batched env auto-resets in
that step, so its final joint state is not kept on the device.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import jax
import numpy as np

from mopa_jax.rollout import FOLLOW


class EpisodeRecorder:
    """Collects the qpos and planner goal of env `index` over its first episode (host side).

    Attributes:
      qpos: list of (nq,) joint states, the initial one first.
      ghosts: list of (dof,) planned-path goals or None (direct actions), one per entry of `qpos`.
      done: the episode has ended (later calls are ignored).
      success: whether it ended in success.
    """

    def __init__(self, index: int = 0):
        self.index = index
        self.qpos: list[np.ndarray] = []
        self.ghosts: list[np.ndarray | None] = []
        self.done = False
        self.success = False

    def __call__(self, rs_before, episodes, rs_after) -> None:
        """Hook of `Evaluator.run`: the rollout state before and after one `advance`, and the episodes that ended
        in it (`rollout.EpisodeStats`)."""
        if self.done:
            return
        i = self.index
        mode, from_planner, path_len, goal_path, q_before, q_after, ended, success = jax.device_get((
            rs_before.mode[i], rs_before.from_planner[i], rs_before.path_len[i], rs_before.path[i],
            rs_before.env.mjx_data.qpos[i], rs_after.env.mjx_data.qpos[i], episodes.mask[i],
            episodes.success[i]))
        if not self.qpos:
            self.qpos.append(np.asarray(q_before, np.float64))
            self.ghosts.append(None)
        if int(mode) != FOLLOW:
            return
        if bool(ended):
            self.done, self.success = True, bool(success)
            return
        ghost = np.asarray(goal_path[int(path_len)], np.float64) if bool(from_planner) else None
        self.qpos.append(np.asarray(q_after, np.float64))
        self.ghosts.append(ghost)
        # The frame before a planned path already shows where it is heading.
        if ghost is not None and self.ghosts[-2] is None:
            self.ghosts[-2] = ghost


def render_frames(env, qpos: list[np.ndarray], ghosts: list[np.ndarray | None], width: int = 480,
                  height: int = 360, camera: str | None = None) -> list[np.ndarray]:
    """(height, width, 3) uint8 frames of `env` at each `qpos` (nq,), with the robot ghosted at `ghosts` (dof,).

    Raises:
      RenderUnavailable: no EGL/OSMesa context could be created.
    """
    from mopa_jax.envs.render import FrameRenderer

    with FrameRenderer(env, width, height, camera) as renderer:
        return [renderer.render(q, ghost=g) for q, g in zip(qpos, ghosts)]


def write_mp4(path: str | Path, frames: list[np.ndarray], fps: int = 10) -> Path:
    """Write `frames` ((H, W, 3) uint8, H and W even) to an H.264 MP4 at `path`; returns the path."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with subprocess (fork + exec at once), which JAX's fork warning flags.
        warnings.filterwarnings("ignore", message="os.fork", category=RuntimeWarning)
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=2, quality=7) as writer:
            for frame in frames:
                writer.append_data(frame)
    return path


def write_video(env, recorder: EpisodeRecorder, path: str | Path, fps: int = 10, width: int = 480,
                height: int = 360) -> Path:
    """Render the episode `recorder` holds and write it to `path` (see `render_frames`, `write_mp4`)."""
    frames = render_frames(env, recorder.qpos, recorder.ghosts, width, height)
    return write_mp4(path, frames, fps)

"""The 4-link planar arm of the 2D tasks (`push2d`, `reach2d`): joint look-ups, reach, lean pair pruning, task facts.

The arm is MoPA-RL's pusher arm (clvrai/mopa-rl, `env/assets/xml/pusher_obstacle.xml`, paper Sec. 4.1): four
0.1 m capsule links on z-axis hinges `joint0`..`joint3` under the base body `body0`, and a fingertip body
0.11 m beyond the last joint. Each task keeps its own MJCF (the tool at the tip, joint limits and actuators
differ); this module holds what their envs share.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mopa_jax.envs.base import Env
from mopa_jax.envs.lean import LeanPhysics, geom_kinds, lean_xml

ARM_JOINTS = ("joint0", "joint1", "joint2", "joint3")
# Largest distance from the base axis each link can reach (m): link i ends 0.1 (i + 1) out, plus the 0.01 capsule
# radius. Geoms of the tool at the tip are the task's to add.
LINK_REACH = {"link0": 0.11, "link1": 0.21, "link2": 0.31, "link3": 0.41}


@dataclass(frozen=True, eq=False)
class PlanarArmEnv(Env):
    """A task of the planar arm: the top camera, the fingertip as IK site (x, y only), the arm's observation."""

    RENDER_CAMERA = "top"
    IK_BOX = ((-0.41, -0.41), (0.41, 0.41))  # x, y of the fingertip; no orientation
    IK_ROT_DIMS = 0

    fingertip_site: int = -1
    fingertip_body: int = -1

    @property
    def ik_site_id(self) -> int:
        return self.fingertip_site

    def _arm_obs(self, data) -> jax.Array:
        """(3 dof,) cos q, sin q and qdot of the arm joints."""
        q = data.qpos[self.robot_qpos_ids]
        return jnp.concatenate([jnp.cos(q), jnp.sin(q), data.qvel[self.robot_qvel_ids]])


def arm_joints(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qpos ids (4,), qvel ids (4,), limits (4, 2) float32 with (-inf, inf) for an unlimited joint) of the arm."""
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS]
    limits = np.array([m.jnt_range[j] if m.jnt_limited[j] else (-np.inf, np.inf) for j in jids], np.float32)
    return np.array([m.jnt_qposadr[j] for j in jids]), np.array([m.jnt_dofadr[j] for j in jids]), limits


def unreachable_pairs(m: mujoco.MjModel, obstacles: tuple[str, ...],
                      reach: dict[str, float] = LINK_REACH) -> set[tuple[str, str]]:
    """(robot geom, obstacle) name pairs the arm can never bring into contact (box obstacle beyond the geom's reach)."""
    out = set()
    for obs in obstacles:
        g = m.geom(obs)
        centre, half = m.geom_pos[g.id][:2], m.geom_size[g.id][:2]
        nearest = float(np.linalg.norm(np.maximum(np.abs(centre) - half, 0.0)))
        out |= {(geom, obs) for geom, r in reach.items() if nearest > r}
    return out


def lean_planar_xml(full_xml: str, obstacles: tuple[str, ...], physics: LeanPhysics, objects: tuple[str, ...] = (),
                    reach: dict[str, float] = LINK_REACH) -> str:
    """The lean MJCF of a planar-arm task: every candidate pair of the full model as an explicit pair, except the
    robot-obstacle pairs beyond reach (`unreachable_pairs`); `objects` are the task's movable bodies."""
    far = unreachable_pairs(mujoco.MjModel.from_xml_string(full_xml), obstacles, reach)

    def rule(a, b):
        return [] if (a.name, b.name) in far or (b.name, a.name) in far else [(a.name, b.name, max(a.condim, b.condim))]

    return lean_xml(full_xml, rule, physics, kinds=lambda m: geom_kinds(m, "body0", objects))

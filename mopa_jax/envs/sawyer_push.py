"""Sawyer Push (paper Sec. 4.1, Fig. 3b; original env `SawyerPushObstacle-v0`, clvrai/mopa-rl,
`env/sawyer/sawyer_push_obstacle.py`).

The 7-DoF Sawyer with passive claws must reach into a tunnel-shaped bin lying on its side on a table and
push the red cube (6 cm) onto the green target disc, 12 cm further inside. Horizon 250 env steps of 0.15 s.

Task definition follows the original code where the paper disagrees (it produced the paper's curves):
- Reward: `0.1 (1 - tanh(10 d_ec))` if d_ec < 0.1, `+ 0.5 (1 - tanh(5 d_ct))` if d_ct < 0.1, `+ 150` and
  terminate if d_ct < 0.06. d_ec is the 3-D distance from the midpoint of the claw-tip sites
  (`right_eef`, `left_eef`) to the cube body; d_ct is the planar (xy) cube-target distance. (Paper:
  reach 0.1 (1 - tanh(5 d)), push 0.3 (1 - tanh(5 d)), success at 0.05.)
- Goal noise: the target slide joints start at U(-0.01, 0.01) each (paper: N(0, 0.02)). The cube pose is
  fixed (it drops ~2 cm onto the tunnel floor in the first step, as in the original).
- Observation (40): joint_pos 7 (raw angles, not sin/cos as the paper says), joint_vel 7, claw qpos 2,
  claw qvel 2, eef_pos 3 (grip_site), eef_quat 4 (xyzw), target_pos 3, cube_pos 3, cube_quat 4 (xyzw),
  gripper_to_cube 3 (grip_site - cube), cube_to_target 2 (cube xy - target xy).
- Arm reset: q_init + N(0, 0.02^2) per joint, zero velocities, no collision check.

Physics: primitive-only collision (the four table legs are capsules); pyramidal cones, Newton 10 / line search
10 on the full model and 8 / 8 on the lean one, no noslip: see `mopa_jax.envs.sawyer` for the settings and the
numbers behind them.
Lean model (`lean_push_xml`, what `make("sawyer_push")` simulates; the planner keeps `push_xml`): the claw
bars and palm are capsules (with box claws the pushed cube ended 11 mm from the full model at 0.01 s, with
capsules 2 mm), claw-cube pairs keep condim 6 (condim 4 moved the cube 9 mm), 147 explicit pairs, 34 slots /
220 rows instead of 346 / 2,650.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mopa_jax.config import TaskPreset, sawyer_push_preset
from mopa_jax.envs.sawyer import ROBOT_OBS_SIZE, SawyerEnv, build_sawyer, xyzw
from mopa_jax.names import name_id
from mopa_jax.envs.lean import LeanPhysics, resolve_physics
from mopa_jax.envs.sawyer_mjcf import capsule_claws, sawyer_lean_xml, scene_xml
from mopa_jax.planner.spec import PlannerSpec

INIT_ARM_QPOS = (0.000457, -0.114, 0.0321, -0.00712, 0.0303, -0.0302, -0.00994)
SUCCESS_DISTANCE = 0.06
SUCCESS_REWARD = 150.0
TARGET_NOISE = 0.01
OBS_SIZE = ROBOT_OBS_SIZE + 15

WORLD = """
    <body name="table" pos="1.05 0 0.8" childclass="world">
      <geom name="table_top" type="box" size="0.4 0.4 0.02" rgba="0.76 0.6 0.42 1"/>
      <geom name="table_leg0" type="capsule" size="0.02 0.38" pos="0.38 0.38 -0.4"/>
      <geom name="table_leg1" type="capsule" size="0.02 0.38" pos="-0.38 -0.38 -0.4"/>
      <geom name="table_leg2" type="capsule" size="0.02 0.38" pos="-0.38 0.38 -0.4"/>
      <geom name="table_leg3" type="capsule" size="0.02 0.38" pos="0.38 -0.38 -0.4"/>
    </body>
    <!-- The original bin is a box turned on its side (a tunnel open along x); written here in world axes. -->
    <body name="bin1" pos="0.93 0 1.02" childclass="world">
      <geom name="bin_side_left" type="box" size="0.2 0.01 0.21" pos="0.05 0.18 0" rgba="0.3 0.3 0.7 0.6"/>
      <geom name="bin_side_right" type="box" size="0.2 0.01 0.21" pos="0.05 -0.18 0" rgba="0.3 0.3 0.7 0.6"/>
      <geom name="bin_roof" type="box" size="0.2 0.18 0.01" pos="0.05 0 0.2" rgba="0.3 0.3 0.7 0.35"/>
      <geom name="bin_floor" type="box" size="0.2 0.18 0.01" pos="0.05 0 -0.2" rgba="0.3 0.3 0.7 1"/>
    </body>
    <body name="cube" pos="0.92 0 0.88">
      <joint name="cube" type="free" damping="0.0005"/>
      <inertial mass="0.0648" pos="0 0 0" diaginertia="3.888e-05 3.888e-05 3.888e-05"/>
      <geom name="cube" class="object" type="box" size="0.03 0.03 0.03" friction="0.95 0.3 0.1" condim="4"
            rgba="1 0 0 1"/>
      <site name="cube" size="0.002"/>
    </body>
    <body name="target" pos="1.04 0 0.85">
      <joint name="target_x" type="slide" axis="1 0 0" range="-0.3 0.3" damping="0" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="0" armature="0"/>
      <inertial mass="0.00565487" pos="0 0 0" diaginertia="1.27423e-06 1.27423e-06 2.54469e-06"/>
      <geom name="target" type="cylinder" size="0.03 0.001" rgba="0.2 0.8 0.2 1"/>
    </body>
"""

CAMERAS = """    <camera name="frontview" pos="2.4 -1.1 1.9" xyaxes="0.42 0.91 0 -0.37 0.17 0.91" fovy="45"/>
"""

# Scene-robot body pairs that stay > 3 cm apart over the joint box (sawyer_mjcf docstring; re-checked in tests).
EXCLUDES: tuple[tuple[str, str], ...] = (("bin1", "right_l1"), ("bin1", "right_l2"), ("bin1", "right_l3"),
                                         ("table", "right_l1"), ("table", "right_l2"), ("table", "right_l3"))


@dataclass(frozen=True, eq=False)
class SawyerPush(SawyerEnv):
    """The Sawyer Push task; build it with `make_sawyer_push` or `mopa_jax.envs.make("sawyer_push")`."""

    # reach 0.1 (1 - tanh(10 d_ec)) <= 0.1 plus push 0.5 (1 - tanh(5 d_ct)) <= 0.5, both at distance 0
    # (clvrai/mopa-rl, `env/sawyer/sawyer_push_obstacle.py`, `compute_reward`).
    MAX_STEP_REWARD = 0.6

    cube_body: int = -1
    target_body: int = -1
    right_eef: int = -1
    left_eef: int = -1
    target_qpos_ids: tuple[int, int] = (-1, -1)

    def _init_task_qpos(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
        noise = jax.random.uniform(key, (2,), minval=-TARGET_NOISE, maxval=TARGET_NOISE)
        return qpos.at[np.array(self.target_qpos_ids)].set(noise)

    def _observe(self, data: mjx.Data) -> jax.Array:
        cube = data.xpos[self.cube_body]
        target = data.xpos[self.target_body]
        return jnp.concatenate([
            self.robot_obs(data), target, cube, xyzw(data.xquat[self.cube_body]),
            data.site_xpos[self.grip_site] - cube, cube[:2] - target[:2],
        ]).astype(jnp.float32)

    def _reward(self, data: mjx.Data):
        cube = data.xpos[self.cube_body]
        claw = 0.5 * (data.site_xpos[self.right_eef] + data.site_xpos[self.left_eef])
        d_ec = jnp.linalg.norm(claw - cube)
        d_ct = jnp.linalg.norm(cube[:2] - data.xpos[self.target_body, :2])
        reach = jnp.where(d_ec < 0.1, 0.1 * (1.0 - jnp.tanh(10.0 * d_ec)), 0.0)
        push = jnp.where(d_ct < 0.1, 0.5 * (1.0 - jnp.tanh(5.0 * d_ct)), 0.0)
        success = d_ct < SUCCESS_DISTANCE
        bonus = jnp.where(success, SUCCESS_REWARD, 0.0)
        terms = {"reach": reach, "push": push, "success_bonus": bonus,
                 "dist_claw_cube": d_ec, "dist_cube_target": d_ct}
        return reach + push + bonus, success, terms

    def planner_spec(self) -> PlannerSpec:
        return self.make_planner_spec(ignored_body_pairs=(("cube", "table"), ("cube", "bin1")))


def push_xml(prune: bool = True) -> str:
    """The Sawyer Push MJCF."""
    return scene_xml("mopa_sawyer_push", "claw", WORLD, excludes=EXCLUDES, prune=prune, cameras=CAMERAS)


LEAN_PHYSICS = LeanPhysics(timestep=0.01, iterations=8, ls_iterations=8, max_contact_points=12)


def lean_push_xml(physics: LeanPhysics = LEAN_PHYSICS) -> str:
    """The lean simulation MJCF of Sawyer Push (module docstring)."""
    return sawyer_lean_xml(push_xml(), physics, objects=("cube",), edit=capsule_claws)


def make_sawyer_push(preset: TaskPreset | None = None, physics: str | LeanPhysics | dict = "lean") -> SawyerPush:
    """Build the Sawyer Push env (MJX model + CPU twin) with `preset` (default: the paper's).

    `physics`: "lean" (default, `LEAN_PHYSICS`), "full" (simulate the planner's full model), a
    `LeanPhysics` or a dict of its fields overriding `LEAN_PHYSICS`.
    """
    lean = resolve_physics(physics, LEAN_PHYSICS)

    def task_ids(m: mujoco.MjModel) -> dict:
        body, site, joint = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_JOINT
        return dict(
            cube_body=name_id(m, body, "cube"), target_body=name_id(m, body, "target"),
            right_eef=name_id(m, site, "right_eef"), left_eef=name_id(m, site, "left_eef"),
            target_qpos_ids=tuple(int(m.jnt_qposadr[name_id(m, joint, j)]) for j in ("target_x", "target_y")),
        )

    return build_sawyer(SawyerPush, name="sawyer_push", xml=push_xml(), preset=preset or sawyer_push_preset(),
                        init_arm_qpos=INIT_ARM_QPOS, obs_size=OBS_SIZE, task_ids=task_ids, physics=lean,
                        lean=lean_push_xml)

"""Sawyer Lift (paper Sec. 4.1, Fig. 3c; original env `SawyerLiftObstacle-v0`, clvrai/mopa-rl,
`env/sawyer/sawyer_lift_obstacle.py`).

The Sawyer with an actuated two-finger gripper must reach into a deep open-top bin, grasp the can and lift
it 5 cm above the bin's rim. 8-D action: 7 joints + a raw gripper command. Horizon 250 env steps of 0.15 s.

Task definition follows the original code where the paper disagrees (it produced the paper's curves):
- Reward: `max(r_reach, r_grasp, r_lift) + 150 [success]`, r_reach = 0.1 (1 - tanh(10 |grip_site - can|)),
  r_grasp = 0.35 [grasp], r_lift = [grasp] (0.35 + 0.15 (1 - tanh(15 max(z_target - z_can, 0)))),
  z_target = z(bin1) + 0.45 = 1.25; success iff grasp and |z_can - 1.25| < 0.05 (paper: "lifted above the
  box"). Grasp = some contact between the can and a left-finger geom (`l_finger_g0`, `l_finger_g1`,
  `l_fingertip_g0`) and some contact with a right-finger geom, read from the MJX contact list of the last
  substep: a contact counts when `dist < includemargin`, as MuJoCo lists contacts (the original scans
  MuJoCo's contact list). Our geoms have margin 0 (see `sawyer_mjcf`), so that is touching or penetrating;
  the original's 1-mm robot margin counted contacts up to 1 mm apart.
- Gripper: the 8th action entry is added to both current finger positions at the start of the env step
  and the finger targets are clipped to the actuator range [-0.0115, 0.020833] (a saturating open/close
  command). Fingers start at 0, which is not open enough for the can (the policy must open first).
- Observation (35): joint_pos 7, joint_vel 7, finger qpos 2, finger qvel 2, eef_pos 3 (grip_site),
  eef_quat 4 (xyzw of right_ee_attchment), cube_pos 3 (can body), cube_quat 4 (xyzw), gripper_to_cube 3.
  The paper lists a goal position in the observation; the original has none.
- Reset: arm q_init + N(0, 0.02^2), fingers 0, the can at its fixed pose; no goal randomisation.

The can: the original collides through a 518-vertex can mesh (radius 0.025, height 0.080). MJX meshes are
slow convex-convex pairs and reject margins, and MJX has no cylinder-box collider (fingers and bin are
boxes), so the can is a box of the same footprint width (5 x 5 x 8 cm, bottom 0.3 mm into the bin floor as
in the original), mass 0.016 kg and the inertia of the original cylinder. A capsule would stand on its
rounded end and topple. Because a can is rotationally symmetric its yaw carries no meaning in the original;
for the box we pick the yaw that aligns its faces with the finger closing axis of a top-down grasp from the
initial pose (`CAN_YAW`), so the natural grasp meets flat faces as it met the can's round side.
`obstacles=False` removes the four bin walls (the paper's uncluttered variant; the floor stays).

Also: after each env step only the 7 arm joints are hard-clipped into range (the original clips every
limited joint, fingers included; the finger limits are enforced by their joint-limit constraints).
Physics settings (pyramidal cones, Newton 10 / line search 10 on the full model, 8 / 8 on the lean one, no
noslip): see `mopa_jax.envs.sawyer`.
Lean model (`lean_lift_xml`, what `make("sawyer_lift")` simulates; the planner keeps `lift_xml`): each finger
is two capsules against everything but the can, which keeps the six finger boxes (the grasp flag reads them):
`l_finger_lean` / `r_finger_lean` over the long box and the fingertip pad, `l_knuckle_lean` / `r_knuckle_lean`
over the knuckle box. They hold 87-92 % of each box's volume (the box edges are rounded off) and stand at most
3.5 mm proud of the boxes across the closing direction (tests/envs/test_lean_cpu.py); 167 explicit pairs
instead of 195, 36 slots / 240 rows instead of 501 / 4,120.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mopa_jax.config import TaskPreset, sawyer_lift_preset
from mopa_jax.envs.sawyer import ROBOT_OBS_SIZE, SawyerEnv, build_sawyer, xyzw
from mopa_jax.names import name_id
from mopa_jax.envs.lean import LeanPhysics, resolve_physics
from mopa_jax.envs.sawyer_mjcf import FINGER_RANGE, sawyer_lean_xml, scene_xml
from mopa_jax.planner.spec import AttachedObject, PlannerSpec

INIT_ARM_QPOS = (-0.0305, -0.7325, 0.03043, 1.16124, 1.87488, 0.0, 0.0)
SUCCESS_REWARD = 150.0
LIFT_HEIGHT = 0.45  # z_target = z(bin1 body) + 0.45
LIFT_TOLERANCE = 0.05
OBS_SIZE = ROBOT_OBS_SIZE + 10
LEFT_FINGER_GEOMS = ("l_finger_g0", "l_finger_g1", "l_fingertip_g0")
RIGHT_FINGER_GEOMS = ("r_finger_g0", "r_finger_g1", "r_fingertip_g0")
CAN_YAW = math.radians(-12.7)  # world yaw of the can box: faces square to the top-down grasp (docstring)
BIN_POS = (0.5, -0.25, 0.8)

_WALLS = """
      <geom name="bin_wall_north" type="box" size="0.21 0.01 0.35" pos="0 0.2 0.05" rgba="0.3 0.3 0.7 0.5"/>
      <geom name="bin_wall_south" type="box" size="0.21 0.01 0.35" pos="0 -0.2 0.05" rgba="0.3 0.3 0.7 0.5"/>
      <geom name="bin_wall_east" type="box" size="0.01 0.2 0.35" pos="0.2 0 0.05" rgba="0.3 0.3 0.7 0.5"/>
      <geom name="bin_wall_west" type="box" size="0.01 0.2 0.35" pos="-0.2 0 0.05" rgba="0.3 0.3 0.7 0.5"/>"""


def _world(obstacles: bool) -> str:
    c, s = math.cos(CAN_YAW / 2), math.sin(CAN_YAW / 2)
    return f"""
    <body name="bin1" pos="{BIN_POS[0]} {BIN_POS[1]} {BIN_POS[2]}" childclass="world">
      <geom name="bin_floor" type="box" size="0.2 0.2 0.02" rgba="0.76 0.6 0.42 1"/>{_WALLS if obstacles else ""}
    </body>
    <body name="table" pos="0.66 0 0.4" childclass="world">
      <geom name="table_collision" type="box" size="0.4 0.73 0.41" rgba="0.35 0.35 0.35 1"/>
    </body>
    <body name="cube" pos="0.55 -0.25 0.86" quat="{c:.6f} 0 0 {s:.6f}">
      <joint name="cube" type="free" damping="0.0005"/>
      <inertial mass="0.015708" pos="0 0 -0.0007" diaginertia="1.08319e-05 1.08319e-05 4.90874e-06"/>
      <geom name="cube" class="object" type="box" size="0.025 0.025 0.04" pos="0 0 -0.0003" condim="4"
            friction="0.95 0.3 0.1" solref="0.001 1" solimp="0.998 0.998 0.001" rgba="0.8 0.05 0.05 1"/>
      <site name="cube" size="0.002"/>
    </body>
"""


CAMERAS = """    <camera name="frontview" pos="2.1 -1.3 2.1" xyaxes="0.53 0.85 0 -0.45 0.28 0.85" fovy="45"/>
"""

# Scene-robot body pairs that stay > 3 cm apart over the joint box (sawyer_mjcf docstring; re-checked in tests).
EXCLUDES: tuple[tuple[str, str], ...] = (("bin1", "right_l1"), ("table", "right_l1"))


@dataclass(frozen=True, eq=False)
class SawyerLift(SawyerEnv):
    """The Sawyer Lift task; build it with `make_sawyer_lift` or `mopa_jax.envs.make("sawyer_lift")`."""

    # max(reach <= 0.1, grasp 0.35, lift <= 0.35 + 0.15): the grasped can at (or above) z_target earns 0.5
    # (clvrai/mopa-rl, `env/sawyer/sawyer_lift_obstacle.py`, `compute_reward`).
    MAX_STEP_REWARD = 0.5

    can_body: int = -1
    can_geom: int = -1
    left_finger_geoms: tuple[int, ...] = ()
    right_finger_geoms: tuple[int, ...] = ()
    z_target: float = BIN_POS[2] + LIFT_HEIGHT

    def _step_target(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        fingers = jnp.clip(data.qpos[self.finger_qpos_ids] + target[self.dof], *FINGER_RANGE)
        return jnp.concatenate([target[: self.dof], fingers])

    def cpu_ctrl(self, d: mujoco.MjData, target: np.ndarray) -> np.ndarray:
        target = np.asarray(target, np.float64)
        fingers = np.clip(d.qpos[self.finger_qpos_ids] + target[self.dof], *FINGER_RANGE)
        return np.concatenate([target[: self.dof], fingers])

    def grasped(self, data: mjx.Data) -> jax.Array:
        """() bool: the can touches a left-finger geom and a right-finger geom (last substep's contacts)."""
        contact = data._impl.contact
        geom = contact.geom
        touching = contact.dist < contact.includemargin
        with_can = touching & (geom == self.can_geom).any(axis=-1)
        left = jnp.isin(geom, jnp.asarray(self.left_finger_geoms)).any(axis=-1)
        right = jnp.isin(geom, jnp.asarray(self.right_finger_geoms)).any(axis=-1)
        return jnp.any(with_can & left) & jnp.any(with_can & right)

    def _observe(self, data: mjx.Data) -> jax.Array:
        can = data.xpos[self.can_body]
        return jnp.concatenate([
            self.robot_obs(data), can, xyzw(data.xquat[self.can_body]), data.site_xpos[self.grip_site] - can,
        ]).astype(jnp.float32)

    def _reward(self, data: mjx.Data):
        can = data.xpos[self.can_body]
        grasp = self.grasped(data)
        d_reach = jnp.linalg.norm(data.site_xpos[self.grip_site] - can)
        reach = 0.1 * (1.0 - jnp.tanh(10.0 * d_reach))
        grasp_r = jnp.where(grasp, 0.35, 0.0)
        lift = jnp.where(grasp, 0.35 + 0.15 * (1.0 - jnp.tanh(15.0 * jnp.maximum(self.z_target - can[2], 0.0))), 0.0)
        success = grasp & (jnp.abs(can[2] - self.z_target) < LIFT_TOLERANCE)
        bonus = jnp.where(success, SUCCESS_REWARD, 0.0)
        terms = {"reach": reach, "grasp": grasp_r, "lift": lift, "success_bonus": bonus,
                 "dist_gripper_can": d_reach, "can_height": can[2], "grasped": grasp.astype(jnp.float32)}
        return jnp.maximum(jnp.maximum(reach, grasp_r), lift) + bonus, success, terms

    def planner_spec(self) -> PlannerSpec:
        return self.make_planner_spec(ignored_body_pairs=(("cube", "table"), ("cube", "bin1")),
                                      attached=AttachedObject("cube", "right_gripper"))


def lift_xml(obstacles: bool = True, prune: bool = True) -> str:
    """The Sawyer Lift MJCF (`obstacles=False`: no bin walls)."""
    return scene_xml("mopa_sawyer_lift", "pick", _world(obstacles), excludes=EXCLUDES, prune=prune, cameras=CAMERAS)


LEAN_PHYSICS = LeanPhysics(timestep=0.01, iterations=8, ls_iterations=8, max_contact_points=12)
# Finger stand-ins against everything but the can: one capsule over the long box and the fingertip pad, one over
# the knuckle box (`_lean_edit`).
_FINGER_LEAN = ({"l_finger_g0": "l_finger_lean", "l_fingertip_g0": "l_finger_lean", "l_finger_g1": "l_knuckle_lean"}
                | {"r_finger_g0": "r_finger_lean", "r_fingertip_g0": "r_finger_lean", "r_finger_g1": "r_knuckle_lean"})


def _substitute(a, b) -> list[tuple[str, str]]:
    """Lean stand-ins: each finger is two capsules for everything but the can (which keeps the boxes)."""

    def lean(g, other):
        return g.name if other.name == "cube" else _FINGER_LEAN.get(g.name, g.name)

    return [(lean(a, b), lean(b, a))]


def _lean_edit(spec: mujoco.MjSpec) -> None:
    # Per finger (claw body frame): a capsule along z over the long box and the fingertip pad (z 0.0025-0.0785 m,
    # y 0.009-0.024 from the claw axis; radius 7.5 mm, 2.5 mm thicker than the 5-mm boxes across the closing
    # direction), and a capsule along y over the knuckle box (radius 8.5 mm = the box's half height, so 3.5 mm
    # thicker across; its flat ends reach the box's y ends).
    for body, sign, finger, knuckle in (("rightclaw", 1, "l_finger_lean", "l_knuckle_lean"),
                                        ("leftclaw", -1, "r_finger_lean", "r_knuckle_lean")):
        spec.body(body).add_geom(name=finger, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.0075, 0.0305, 0],
                                 pos=[0, sign * 0.0165, 0.0405], rgba=[0, 0, 0, 0], group=3)
        spec.body(body).add_geom(name=knuckle, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.0085, 0.0165, 0],
                                 pos=[-sign * 0.005, -sign * 0.003, 0.0083], quat=[0.7071068, 0.7071068, 0, 0],
                                 rgba=[0, 0, 0, 0], group=3)


def lean_lift_xml(physics: LeanPhysics = LEAN_PHYSICS, obstacles: bool = True) -> str:
    """The lean simulation MJCF of Sawyer Lift (module docstring)."""
    return sawyer_lean_xml(lift_xml(obstacles), physics, objects=("cube",), substitute=_substitute, edit=_lean_edit)


def make_sawyer_lift(preset: TaskPreset | None = None, obstacles: bool = True,
                     physics: str | LeanPhysics | dict = "lean") -> SawyerLift:
    """Build the Sawyer Lift env with `preset` (default: the paper's); `obstacles=False` drops the bin walls.

    `physics`: "lean" (default, `LEAN_PHYSICS`), "full" (simulate the planner's full model), a
    `LeanPhysics` or a dict of its fields overriding `LEAN_PHYSICS`.
    """
    lean = resolve_physics(physics, LEAN_PHYSICS)

    def task_ids(m: mujoco.MjModel) -> dict:
        geom = mujoco.mjtObj.mjOBJ_GEOM
        return dict(
            can_body=name_id(m, mujoco.mjtObj.mjOBJ_BODY, "cube"), can_geom=name_id(m, geom, "cube"),
            left_finger_geoms=tuple(name_id(m, geom, g) for g in LEFT_FINGER_GEOMS),
            right_finger_geoms=tuple(name_id(m, geom, g) for g in RIGHT_FINGER_GEOMS),
        )

    return build_sawyer(SawyerLift, name="sawyer_lift", xml=lift_xml(obstacles), preset=preset or sawyer_lift_preset(),
                        init_arm_qpos=INIT_ARM_QPOS, obs_size=OBS_SIZE, gripper_dim=1, n_ctrl=9, task_ids=task_ids,
                        physics=lean, lean=lambda p: lean_lift_xml(p, obstacles))

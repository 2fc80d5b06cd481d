"""Sawyer Assembly (paper Sec. 4.1, Fig. 3d; original env `SawyerAssemblyObstacle-v0`,
clvrai/mopa-rl, `env/sawyer/sawyer_assembly_obstacle.py`).

The Sawyer holds a table leg (the "peg", welded to its claw gripper) and must carry it around the three
legs already mounted on an upside-down toy tabletop and insert it tip-down into the octagonal socket at the
tabletop's free corner. Horizon 250 env steps of 0.15 s.

Task definition follows the original code where the paper disagrees (it produced the paper's curves):
- Reward: `0.4 (1 - tanh(15 d_h))` if d_h < 0.3, `+ 150` and terminate if d_b < 0.025, with
  d_h = |pegHead - hole| (the socket mouth) and d_b = |pegHead - hole_bottom| (2 cm deeper). (Paper: shaping
  and success both towards the hole bottom, success at 0.05.)
- The furniture (tabletop + three legs) is a free body starting at the original's pose (not randomised),
  so the robot can push it; the paper says its pose is fixed. Its tabletop starts 2.3 mm inside the table
  and settles in the first steps, as in the original.
- Observation (38): joint_pos 7, joint_vel 7, claw qpos 2, claw qvel 2, eef_pos 3 (grip_site), eef_quat 4
  (xyzw), hole 3, pegHead 3, pegEnd 3, peg_quat 4 (w, x, y, z: the original's one wxyz quaternion).
- Arm reset: q_init + N(0, 0.02^2), zero velocities.
- The peg is part of the robot's kinematic tree, so the planner checks it as robot.

Geometry: the peg and leg cylinders are capsules with the same end points (half-length reduced by the
radius); the tabletop's mesh is visual-only in the original, so its collision boxes are kept as they are.
Masses follow the original's mesh-derived inertials (clvrai/mopa-rl,
`env/assets/xml/sawyer_assembly_obstacle.xml`; tabletop 1.59 kg: the collision boxes' share plus a 2-cm slab
standing in for the mesh). `obstacles=False` removes the three mounted legs (the paper's uncluttered variant).
Physics settings (pyramidal cones, Newton 10 / line search 10 on the full model, 8 / 8 on the lean one, no
noslip): see `mopa_jax.envs.sawyer`.
Lean model (`lean_assembly_xml`, what `make("sawyer_assembly")` simulates; the planner keeps `assembly_xml`):
the tabletop's plate and four rims are one box against the table (`tabletop_lean`: they rest on it through 20
box-box contacts, now 4) and two boxes against everything else (`tabletop_lean_a`, `_b`), which leave the
socket corner open as the rims do, so that the peg passes the hole bottom as in the full model (47 mm below the
mouth; tests/envs/test_lean_cpu.py); the eight socket boxes are one box (`socket_lean`) for every geom but the
thin peg end, claws capsules, every pair condim 3 (the peg and claws lose torsional/rolling friction on the
furniture), 221 explicit pairs instead of 346, one condim group of 24 slots / 96 rows instead of 819 / 5,892.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from mopa_jax.config import TaskPreset, sawyer_assembly_preset
from mopa_jax.envs.sawyer import ROBOT_OBS_SIZE, SawyerEnv, build_sawyer
from mopa_jax.names import name_id
from mopa_jax.envs.lean import LeanPhysics, resolve_physics
from mopa_jax.envs.sawyer_mjcf import capsule_claws, sawyer_lean_xml, scene_xml
from mopa_jax.planner.spec import PlannerSpec

INIT_ARM_QPOS = (0.427, 0.13, 0.0557, 0.114, -0.0622, 0.0276, 0.00356)
SUCCESS_DISTANCE = 0.025
SHAPING_RADIUS = 0.3
SUCCESS_REWARD = 150.0
OBS_SIZE = ROBOT_OBS_SIZE + 13
LEG_BODIES = ("0_part0", "1_part1", "2_part2")
FURNITURE_BODIES = ("4_part4",) + LEG_BODIES

# Socket: eight boxes around the hole at the tabletop corner (local frame of 4_part4, which is upside down).
_SOCKET = (
    ((0.225, -0.268), (1, 0, 0, 0)), ((0.225, -0.182), (1, 0, 0, 0)),
    ((0.268, -0.225), (0.7071067, 0, 0, -0.7071068)), ((0.177, -0.225), (0.7071067, 0, 0, -0.7071068)),
    ((0.255, -0.253), (0.9238796, 0, 0, 0.3826834)), ((0.255, -0.197), (0.9238796, 0, 0, -0.3826834)),
    ((0.195, -0.258), (0.9238796, 0, 0, -0.3826834)), ((0.195, -0.190), (0.9238796, 0, 0, 0.3826834)),
)
_PLATE = (
    ("tabletop_plate", (0, 0, 0.032), (0.2, 0.2, 0.01), "0.001 1"),
    ("tabletop_rim0", (0.228, 0, 0.032), (0.028, 0.185, 0.01), "0.001 0"),
    ("tabletop_rim1", (-0.228, 0, 0.032), (0.028, 0.185, 0.01), "0.001 0"),
    ("tabletop_rim2", (0, -0.228, 0.032), (0.185, 0.028, 0.01), "0.001 0"),
    ("tabletop_rim3", (0, 0.228, 0.032), (0.185, 0.028, 0.01), "0.001 0"),
)
# Mounted legs: body position in the furniture frame and the leg axis offset inside the body.
_LEGS = (
    ("0_part0", (0.0, 0.0, 0.1), (0.05, -0.05)),
    ("1_part1", (-0.3503393216240939, 0.3503393216240939, 0.1), (-0.05, 0.05)),
    ("2_part2", (0.0, 0.3503393216240939, 0.1), (0.05, 0.05)),
)
_WOOD = 'rgba="0.82 0.71 0.55 1"'


def _furniture(obstacles: bool) -> str:
    socket = "\n".join(
        f'        <geom name="socket{i}" type="box" size="0.02 0.015 0.03" pos="{x} {y} -0.00268" '
        f'quat="{" ".join(map(str, q))}" solref="0.001 1" {_WOOD}/>'
        for i, ((x, y), q) in enumerate(_SOCKET))
    plate = "\n".join(
        f'        <geom name="{n}" type="box" size="{" ".join(map(str, s))}" pos="{" ".join(map(str, p))}" '
        f'solref="{r}" {_WOOD}/>' for n, p, s, r in _PLATE)
    legs = ""
    if obstacles:
        for name, pos, (ox, oy) in _LEGS:
            legs += f"""
      <body name="{name}" pos="{pos[0]} {pos[1]} {pos[2]}" childclass="object">
        <inertial mass="0.070023" pos="{ox} {oy} -0.00730854" diaginertia="0.00254837 0.00254837 2.37876e-05"/>
        <geom name="{name}_top" type="capsule" size="0.027 0.133" pos="{ox} {oy} 0.15" solref="0.001 1" {_WOOD}/>
        <geom name="{name}_bottom" type="capsule" size="0.025 0.145" pos="{ox} {oy} -0.18" solref="0.001 1" {_WOOD}/>
      </body>"""
    return f"""
    <body name="furniture" pos="0.9 -0.1 1.08" quat="1 0 0 0.5">
      <joint name="furniture" type="free" damping="0.0001"/>
      <body name="4_part4" pos="-0.17516966081204696 0.17516964229908347 -0.22027505841291783" quat="0 0 -1 0"
            childclass="object">
        <inertial mass="1.59" pos="0.00406414 -0.00407095 0.03137184"
                  fullinertia="0.0351237 0.0351195 0.0700538 0.00142624 0.000220035 -0.000220408"/>
        <site name="hole" pos="0.225 -0.225 0" size="0.005" rgba="0 0 1 0.3"/>
        <site name="hole_bottom" pos="0.225 -0.225 0.02" size="0.005" rgba="0 0 1 0.3"/>
{socket}
{plate}
      </body>{legs}
    </body>"""


_TABLE = """
    <body name="table" pos="0.66 0 0.41" childclass="world">
      <geom name="table_collision" type="box" size="0.4 0.6 0.41" rgba="0.35 0.35 0.35 1"/>
    </body>"""

CAMERAS = """    <camera name="frontview" pos="2.2 -1.4 2.0" xyaxes="0.54 0.84 0 -0.41 0.26 0.87" fovy="45"/>
"""

# Scene-robot body pairs that stay > 3 cm apart over the joint box (sawyer_mjcf docstring; re-checked in tests).
# The free furniture is pruned only against the shoulder link, which it could reach only by being lifted
# to 1.2 m (sampled minimum distance: > 10 cm from the tabletop and the two legs named here).
EXCLUDES: tuple[tuple[str, str], ...] = (("table", "right_l1"), ("4_part4", "right_l1"), ("0_part0", "right_l1"),
                                         ("2_part2", "right_l1"))


@dataclass(frozen=True, eq=False)
class SawyerAssembly(SawyerEnv):
    """The Sawyer Assembly task; build it with `make_sawyer_assembly` or `make("sawyer_assembly")`."""

    # 0.4 (1 - tanh(15 d_h)) <= 0.4, at d_h = 0 (clvrai/mopa-rl, `env/sawyer/sawyer_assembly_obstacle.py`,
    # `compute_reward`).
    MAX_STEP_REWARD = 0.4

    peg_body: int = -1
    peg_head: int = -1
    peg_end: int = -1
    hole: int = -1
    hole_bottom: int = -1
    leg_geoms: tuple[int, ...] = ()

    def _observe(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([
            self.robot_obs(data), data.site_xpos[self.hole], data.site_xpos[self.peg_head],
            data.site_xpos[self.peg_end], data.xquat[self.peg_body],
        ]).astype(jnp.float32)

    def _reward(self, data: mjx.Data):
        head = data.site_xpos[self.peg_head]
        d_h = jnp.linalg.norm(head - data.site_xpos[self.hole])
        d_b = jnp.linalg.norm(head - data.site_xpos[self.hole_bottom])
        shaping = jnp.where(d_h < SHAPING_RADIUS, 0.4 * (1.0 - jnp.tanh(15.0 * d_h)), 0.0)
        success = d_b < SUCCESS_DISTANCE
        bonus = jnp.where(success, SUCCESS_REWARD, 0.0)
        terms = {"insert": shaping, "success_bonus": bonus, "dist_head_hole": d_h, "dist_head_bottom": d_b}
        return shaping + bonus, success, terms

    def planner_spec(self) -> PlannerSpec:
        names = {mujoco.mj_id2name(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, b) for b in range(self.mj_model.nbody)}
        return self.make_planner_spec(
            ignored_body_pairs=tuple((b, "table") for b in FURNITURE_BODIES if b in names))


def assembly_xml(obstacles: bool = True, prune: bool = True) -> str:
    """The Sawyer Assembly MJCF (`obstacles=False`: no mounted legs)."""
    excludes = tuple(p for p in EXCLUDES if obstacles or not set(p) & set(LEG_BODIES))
    return scene_xml("mopa_sawyer_assembly", "peg", _TABLE + _furniture(obstacles), excludes=excludes, prune=prune,
                     cameras=CAMERAS)


LEAN_PHYSICS = LeanPhysics(timestep=0.01, iterations=8, ls_iterations=8, max_contact_points=24)
_PLATE_GEOMS = frozenset(n for n, *_ in _PLATE)


# Lean stand-ins of the plate and rims (furniture-part frame): one box against the table, and two boxes against
# everything else that leave the socket corner (x, y > 0.185 / < -0.185 around the hole axis at (0.225, -0.225))
# open as the plate and rims do, so that the peg can pass the hole bottom as in the full model.
_TABLETOP_TABLE = ("tabletop_lean", (0.0, 0.0), (0.256, 0.256))
_TABLETOP_OPEN = (("tabletop_lean_a", (-0.0355, 0.0), (0.2205, 0.256)),
                  ("tabletop_lean_b", (0.2205, 0.0355), (0.0355, 0.2205)))


def _substitute(a, b) -> list[tuple[str, str]]:
    """Lean stand-ins: the plate and rims are one box against the table and two boxes with the socket corner
    open against every other geom; the socket one box for all but the thin peg end (the only part that enters
    the hole)."""

    def lean(g, other) -> list[str]:
        if g.name in _PLATE_GEOMS:
            return [_TABLETOP_TABLE[0]] if other.kind == "static" else [n for n, *_ in _TABLETOP_OPEN]
        if g.name.startswith("socket") and other.name != "peg_thin":
            return ["socket_lean"]
        return [g.name]

    return [(x, y) for x in lean(a, b) for y in lean(b, a)]


def _lean_edit(spec: mujoco.MjSpec) -> None:
    capsule_claws(spec)
    body = spec.body("4_part4")
    box = mujoco.mjtGeom.mjGEOM_BOX
    # Plate + rims (their union's footprint: the rims reach 0.256 m), and the socket's bounding box.
    for name, (x, y), (hx, hy) in (_TABLETOP_TABLE,) + _TABLETOP_OPEN:
        body.add_geom(name=name, type=box, size=[hx, hy, 0.01], pos=[x, y, 0.032], solref=[0.001, 1],
                      rgba=[0, 0, 0, 0], group=3)
    body.add_geom(name="socket_lean", type=box, size=[0.0605, 0.0589, 0.03], pos=[0.2225, -0.2241, -0.00268],
                  solref=[0.001, 1], rgba=[0, 0, 0, 0], group=3)


def lean_assembly_xml(physics: LeanPhysics = LEAN_PHYSICS, obstacles: bool = True) -> str:
    """The lean simulation MJCF of Sawyer Assembly (module docstring)."""
    return sawyer_lean_xml(assembly_xml(obstacles), physics, objects=("furniture",), substitute=_substitute,
                           edit=_lean_edit, object_condim=3)


def make_sawyer_assembly(preset: TaskPreset | None = None, obstacles: bool = True,
                         physics: str | LeanPhysics | dict = "lean") -> SawyerAssembly:
    """Build the Sawyer Assembly env; `obstacles=False` removes the three mounted legs.

    `physics`: "lean" (default, `LEAN_PHYSICS`), "full" (simulate the planner's full model), a
    `LeanPhysics` or a dict of its fields overriding `LEAN_PHYSICS`.
    """
    lean = resolve_physics(physics, LEAN_PHYSICS)

    def task_ids(m: mujoco.MjModel) -> dict:
        site = mujoco.mjtObj.mjOBJ_SITE
        legs = [g for g in range(m.ngeom)
                if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) in LEG_BODIES]
        return dict(
            peg_body=name_id(m, mujoco.mjtObj.mjOBJ_BODY, "peg"), peg_head=name_id(m, site, "pegHead"),
            peg_end=name_id(m, site, "pegEnd"), hole=name_id(m, site, "hole"),
            hole_bottom=name_id(m, site, "hole_bottom"), leg_geoms=tuple(legs),
        )

    return build_sawyer(SawyerAssembly, name="sawyer_assembly", xml=assembly_xml(obstacles),
                        preset=preset or sawyer_assembly_preset(), init_arm_qpos=INIT_ARM_QPOS,
                        obs_size=OBS_SIZE, task_ids=task_ids, physics=lean,
                        lean=lambda p: lean_assembly_xml(p, obstacles))

"""MJCF builder for the Sawyer arm and its three gripper variants (the original's
`env/assets/xml/common/sawyer_*chain.xml` and `gripper_*chain.xml`, clvrai/mopa-rl), primitives only.

The original model (Vikash Kumar's Sawyer for MuJoCo 2.0, as used by MoPA-RL) collides through a few
primitives and draws meshes. We keep the kinematic chain, joint ranges, damping, armature, actuators and
collision primitives of the original and write every dimension ourselves:

- Colliding cylinders become capsules with the half-length reduced by the radius (same end points), since
  MJX has no cylinder-box collider. Flat cylinders whose radius exceeds their half-length (the right_l6
  wrist disc and the claw-gripper palm) become boxes of equal cross-section area (half side
  = r * sqrt(pi) / 2) and equal height. Visual-only geoms may stay cylinders.
- Inertials are explicit. Bodies whose original inertia came from visual meshes (right_l4/l5/l6, the
  assembly peg) get the masses MuJoCo derives from the original's meshes, with the inertia of the original
  collision primitive scaled to that mass (their exact mesh inertias are unknown to us; gravity and
  Coriolis forces are compensated exactly anyway, because the controller feeds back this model's own bias
  force).
- No ghost robots, no meshes, no textures.
- Contact margin 0 on every geom (the original gives the robot geoms 1 mm). MJX's box-box collider reports
  only penetrating points (dist = 1 otherwise) while the solver pushes a pair to `dist = margin`, so with a
  margin every box contact (fingers/claws vs can, cube, bin, table) switches off as soon as it works and
  chatters: measured on Sawyer Lift, a can squeezed by the fingers slipped 1.5 mm per env step and the grasp
  flag read false in 7 of 8 steps; with margin 0 the can stays within 0.1 mm, the grasp holds in every step
  and MJX equals the CPU twin (1.2496 m). MJX also sums the two geoms' margins where MuJoCo takes the
  larger. The planner's validity rule (dist <= -2 mm) is unaffected.

Collision filtering. Every colliding geom belongs to one of four classes, encoded in contype/conaffinity:
ARM (links l1..l6, gripper, peg), BASE (parts fixed to the world or turned only by right_j0: base link,
pedestal, controller box, l0, head, screen), WORLD (static scene: table, bins, ground) and OBJECT (the
manipulated body). ARM collides with everything, BASE only with ARM, WORLD with ARM and OBJECT, OBJECT with
all but BASE. Body-pair `<exclude>`s then remove robot-robot and robot-scene pairs that stay more than 3 cm
apart over the whole joint box (found offline with 1e5 uniform joint samples at a 10 cm contact margin plus
local refinement of the closest samples; `tests/envs/test_sawyer_mjcf.py` re-checks them with 2e4 fresh
samples at 1 cm), and the claw/finger pairs of one hand. MuJoCo's own filters add parent/child and
static/static exclusion. The planner sees the same pairs (it compiles the same MJCF).

Candidate geom pairs MJX evaluates every substep (`contact_budget`; contact slots / pyramidal rows):
  Push      250 (525 / 3610) if every colliding geom collided with every other, as in the original's
            filter; 205 (445 / 3262) with the classes; 147 (346 / 2650) with the excludes;
  Lift      284 (675 / 5276) -> 248 -> 195 (501 / 4120); 139 without bin walls;
  Assembly  524 (1155 / 7452) -> 395 -> 346 (819 / 5892); 266 without the mounted legs.
The original scenes (with ghost robots) have 250 / 301 / 524 (MuJoCo's filters on the original's
`env/assets/xml/sawyer_*_obstacle.xml`).

Two models per task. The *full* model (`scene_xml`, the task's `*_xml()`) keeps the collision semantics
above; the planner always checks against it (`PlannerSpec.mjcf_xml`), so a path is rejected for every
contact the original planner rejects. The *lean* model (`sawyer_lean_xml`, the task's `lean_*_xml()`, built
by `mopa_jax.envs.lean`) is what `make(name)` simulates; `make(name, physics="full")` simulates the full one.
The lean model has the same bodies, joints, sites, masses and actuators (and the same ids for them) and
replaces dynamic contacts by explicit pairs (`sawyer_rule`):
- robot-robot and robot-static pairs condim 3 (the full model's gripper geoms have condim 6; frictionless
  condim 1 would be cheaper but moved the arm 0.019 rad from the full model where it slides along the Push
  tunnel roof, vs 0.005 rad with friction, and a separate condim group costs its own slots), pairs with the
  manipulated object unchanged (condim up to 6; Assembly: 3);
- the claw bars and palm of the claw gripper are capsules (`capsule_claws`), the Lift fingers are one
  capsule each against everything but the can, the Assembly tabletop's plate and rims one box, its socket
  one box against everything but the thin peg end (task modules);
- implicitfast at 0.01 s (15 substeps per 0.15 s env step instead of 75), Newton 8 / line search 8 at
  tolerance 1e-6, and `max_contact_points` 12 per condim group (Assembly 24), sized from the worst case we could
  produce: peak touching contacts of one condim group over the scripted solutions, 6 x 100 random direct steps
  and a random policy pressing the grip site into each of four obstacles per task for 100 steps (CPU MuJoCo on
  the uncapped lean model: Push 4, Lift 9 at the grasp and 4 pressing, Assembly 9 pressing), so every budget
  is at least twice the worst CPU case (tests/envs/test_lean_cpu.py); MJX's colliders may report more
  contacts per pair than CPU MuJoCo's (in MJX, random steps that shove the free furniture once filled 12
  slots where CPU MuJoCo counted 6), so the MJX pressing rows of tests/envs/test_lean.py check for overflow
  too, and the trainer counts overflowing steps (`contact_overflow_steps`, `eval_contact_overflow_steps`).
Slots / rows (`contact_budget`): Push 346 / 2650 -> 34 / 220, Lift 501 / 4120 -> 36 / 240, Assembly
819 / 5892 -> 24 / 96; candidate pairs 147 -> 147, 195 -> 167, 346 -> 221. Measured against the full model
(tests/envs/test_lean.py): see the task modules and `mopa_jax.envs.sawyer`.
"""

from __future__ import annotations

import math
from typing import Callable, Iterable

import mujoco

from mopa_jax.envs.lean import GeomInfo, LeanPhysics, PairRule, contact_budget, geom_kinds, lean_xml

ARM, BASE, WORLD, OBJECT = 1, 2, 4, 8
_ARM_AFFINITY = ARM | BASE | WORLD | OBJECT
_AREA_HALF = math.sqrt(math.pi) / 2.0  # box half side with the area of a unit-radius disc

ARM_JOINTS = tuple(f"right_j{i}" for i in range(7))
ARM_KP = (500.0, 500.0, 200.0, 200.0, 50.0, 50.0, 50.0)
ARM_FORCE = (100.0, 100.0, 75.0, 75.0, 50.0, 50.0, 50.0)
ARM_CTRL = (3.04, 3.80, 3.04, 3.04, 2.98, 2.98, 4.71)
FINGER_RANGE = (-0.0115, 0.020833)
GRIPPERS = ("claw", "pick", "peg")


def _v(x: Iterable[float]) -> str:
    return " ".join(f"{float(a):.6g}" for a in x)


def _flat_disc_box(radius: float, half_height: float) -> str:
    """Box half-sizes with the cross-section area of a disc of `radius` (its axis is the box z)."""
    h = radius * _AREA_HALF
    return _v((h, h, half_height))


def _scaled(mass: float, base_mass: float, inertia: tuple[float, float, float]) -> str:
    return _v(i * mass / base_mass for i in inertia)


DEFAULTS = f"""
  <default>
    <geom contype="0" conaffinity="0" group="1" friction="1 0.005 0.0001"/>
    <default class="arm">
      <joint limited="true" damping="10" armature="0.1"/>
      <geom contype="{ARM}" conaffinity="{_ARM_AFFINITY}" group="0" solref="0.008 1"
            solimp="0.95 0.95 0.01" rgba="0.55 0.08 0.08 1"/>
      <position ctrllimited="true" forcelimited="true"/>
      <default class="gripper">
        <joint damping="100" armature="5" limited="true"/>
        <geom friction="1 0.5 0.001" condim="6" rgba="0.2 0.2 0.2 1"/>
      </default>
      <default class="arm_visual">
        <geom contype="0" conaffinity="0" group="1" margin="0" rgba="0.55 0.08 0.08 1"/>
      </default>
    </default>
    <default class="base">
      <geom contype="{BASE}" conaffinity="{ARM}" group="0" solref="0.008 1"
            solimp="0.95 0.95 0.01" rgba="0.15 0.15 0.15 1"/>
    </default>
    <default class="world">
      <geom contype="{WORLD}" conaffinity="{ARM | OBJECT}" group="0" rgba="0.45 0.35 0.25 1"/>
    </default>
    <default class="object">
      <geom contype="{OBJECT}" conaffinity="{ARM | WORLD | OBJECT}" group="0"/>
    </default>
  </default>
"""

# Explicit inertials (mass, com, quat, diaginertia) of the moving arm bodies, from the original XML.
_L4 = _scaled(3.613, 2.29022, (0.02611, 0.02611, 0.00224155))
_L5 = _scaled(1.843, 1.01788, (0.00275977, 0.00275977, 0.000953305))
_L6 = _scaled(0.833, 0.475166, (0.000458337, 0.000458337, 0.000718688))


def _claw_gripper(peg: bool) -> str:
    """Passive two-claw gripper (Push, Assembly), optionally with the welded table-leg peg (Assembly)."""
    lo = 0.0 if peg else -0.008
    peg_xml = ""
    if peg:
        peg_xml = f"""
                <body name="peg" pos="0.08 -0.05 0.1">
                  <inertial mass="0.061" pos="-0.05 0.05 0.0264828"
                            diaginertia="{_scaled(0.061, 0.0601301, (0.0020518, 0.0020518, 1.79154e-05))}"/>
                  <geom name="peg_thick" type="capsule" size="0.026 0.139" pos="-0.05 0.05 0.16" solref="0.001 1"
                        rgba="0.82 0.71 0.55 1"/>
                  <geom name="peg_thin" type="capsule" size="0.022 0.143" pos="-0.05 0.05 -0.16" solref="0.001 1"
                        rgba="0.82 0.71 0.55 1"/>
                  <site name="pegHead" pos="-0.05 0.05 -0.33" size="0.011" rgba="0 0 1 0.3"/>
                  <site name="pegEnd" pos="-0.05 0.05 0.33" size="0.014" rgba="0 0 1 0.3"/>
                </body>"""
    return f"""
              <body name="clawGripper" pos="0 0 0.045" quat="-0.707107 0 0.707107 0" childclass="gripper">
                <inertial mass="0.147454" pos="-0.0187916 0 0" quat="0.707107 0.707107 -0.000612783 0.000612783"
                          diaginertia="8.88486e-05 7.65819e-05 6.05819e-05"/>
                <geom name="claw_palm" type="box" size="0.01 0.04 0.01"/>
                <geom name="claw_mount" type="box" size="{_v((0.015, 0.035 * _AREA_HALF, 0.035 * _AREA_HALF))}"
                      pos="-0.024 0 0"/>
                <body name="rightclaw" pos="0.01 0.015 0">
                  <inertial mass="0.01" pos="0 0 0" diaginertia="1.66667e-07 8.41667e-06 8.41667e-06"/>
                  <joint name="rc_close" type="slide" axis="0 -1 0" range="{lo:g} 0.015"/>
                  <geom name="rightclaw_it" type="box" size="0.05 0.005 0.005"/>
                  <site name="right_eef" pos="0.045 0 0" size="0.01" rgba="1 0 0 0"/>
                </body>
                <body name="leftclaw" pos="0.01 0.02 0">
                  <inertial mass="0.01" pos="0 -0.04 0" diaginertia="1.66667e-07 8.41667e-06 8.41667e-06"/>
                  <joint name="lc_close" type="slide" axis="0 1 0" range="{lo:g} 0.015"/>
                  <geom name="leftclaw_it" type="box" size="0.05 0.005 0.005" pos="0 -0.04 0"/>
                  <site name="left_eef" pos="0.045 -0.04 0" size="0.01" rgba="1 0 0 0"/>
                </body>{peg_xml}
              </body>"""


def _pick_gripper() -> str:
    """Actuated two-finger gripper (Lift). Finger collision boxes keep the original sizes and names."""
    f_lo, f_hi = FINGER_RANGE
    return f"""
              <body name="clawGripper" pos="0 0 0.0245" quat="0.707105 0 0 0.707108" childclass="gripper">
                <inertial mass="1e-08" pos="0 0 0" diaginertia="1e-08 1e-08 1e-08"/>
                <geom name="claw_mount" type="box" size="{_flat_disc_box(0.035, 0.015)}" pos="0 0 -0.0145"/>
                <body name="right_gripper_base" pos="0 0 0.025">
                  <inertial mass="0.3" pos="0 0 0" quat="-0.5 0.5 0.5 0.5" diaginertia="3e-08 2e-08 2e-08"/>
                  <geom name="gripper_base" type="capsule" size="0.029 0.021" quat="0.707107 0.707107 0 0"/>
                  <body name="right_gripper" pos="0 0 0.095">
                    <inertial mass="0.0001" pos="0 0 0" diaginertia="1e-10 1e-10 1e-10"/>
                    <site name="grip_site" pos="0 0 0" size="0.01" rgba="1 0 0 0"/>
                  </body>
                  <body name="rightclaw" pos="0 0.01 0.02">
                    <inertial mass="0.02" pos="0 0 0" diaginertia="0.01 0.01 0.01"/>
                    <joint name="rc_close" type="slide" axis="0 -1 0" range="{f_lo} {f_hi}"/>
                    <geom name="l_finger_g0" type="box" size="0.005 0.00675 0.0375" pos="0 0.01725 0.04"
                          friction="0 0 0"/>
                    <geom name="l_finger_g1" type="box" size="0.005 0.025 0.0085" pos="-0.005 -0.003 0.0083"
                          friction="0 0 0"/>
                    <body name="r_gripper_l_finger_tip" pos="0 0.01725 0.075">
                      <inertial mass="0.01" pos="0 0 0" diaginertia="0.01 0.01 0.01"/>
                      <geom name="l_fingertip_g0" type="box" size="0.004 0.004 0.0185" pos="0 -0.0045 -0.015"
                            friction="0 0 0"/>
                    </body>
                  </body>
                  <body name="leftclaw" pos="0 -0.01 0.02">
                    <inertial mass="0.02" pos="0 0 0" diaginertia="0.01 0.01 0.01"/>
                    <joint name="lc_close" type="slide" axis="0 1 0" range="{f_lo} {f_hi}"/>
                    <geom name="r_finger_g0" type="box" size="0.005 0.00675 0.0375" pos="0 -0.01725 0.04"
                          friction="0 0 0"/>
                    <geom name="r_finger_g1" type="box" size="0.005 0.025 0.0085" pos="0.005 0.003 0.0083"
                          friction="0 0 0"/>
                    <body name="r_gripper_r_finger_tip" pos="0 -0.01725 0.075">
                      <inertial mass="0.01" pos="0 0 0" diaginertia="0.01 0.01 0.01"/>
                      <geom name="r_fingertip_g0" type="box" size="0.004 0.004 0.0185" pos="0 0.0045 -0.015"
                            friction="0 0 0"/>
                    </body>
                  </body>
                </body>
              </body>"""


def arm_xml(gripper: str) -> str:
    """The Sawyer body tree (worldbody content): base at (0, 0, 0.95), 7 hinge joints, `gripper` variant.

    Args:
      gripper: "claw" (Push: passive claws), "pick" (Lift: actuated fingers) or "peg" (Assembly: passive
        claws + welded peg).
    """
    if gripper not in GRIPPERS:
        raise ValueError(f"unknown gripper {gripper!r}; valid: {GRIPPERS}")
    hand = _pick_gripper() if gripper == "pick" else _claw_gripper(peg=gripper == "peg")
    # grip_site sits at right_ee_attchment for the claw grippers and between the fingertips for "pick".
    grip_site = "" if gripper == "pick" else '<site name="grip_site" pos="0 0 0" size="0.01" rgba="1 0 0 0"/>'
    return f"""
    <body name="base" pos="0 0 0.95" childclass="base">
      <geom name="controller_box" type="box" size="0.11 0.2 0.265" pos="-0.325 0 -0.38"/>
      <geom name="pedestal_feet" class="arm_visual" type="box" size="0.385 0.35 0.155" pos="-0.1225 0 -0.758"
            rgba="0.15 0.15 0.15 1"/>
      <geom name="pedestal" type="capsule" size="0.18 0.13" pos="-0.02 0 -0.29" rgba="0.15 0.15 0.15 1"/>
      <geom name="right_arm_base_link1" type="capsule" size="0.08 0.04" pos="0 0 0.12"/>
      <body name="right_l0" pos="0 0 0.08">
        <inertial mass="5.3213" pos="0.024366 0.010969 0.14363" quat="0.894823 0.00899958 -0.170275 0.412573"
                  diaginertia="0.0651588 0.0510944 0.0186218"/>
        <joint name="right_j0" class="arm" axis="0 0 1" range="-3.0503 3.0503" damping="50"/>
        <geom name="right_l0_g1" type="sphere" size="0.07" pos="0.08 0 0.23" rgba="0.55 0.08 0.08 1"/>
        <body name="head" pos="0 0 0.2965">
          <inertial mass="1.5795" pos="0.0053207 -2.6549e-05 0.1021"
                    quat="0.999993 7.08405e-05 -0.00359857 -0.000626247" diaginertia="0.0118334 0.00827089 0.00496574"/>
          <geom name="head_g1" type="sphere" size="0.18" pos="0 0 0.08" rgba="0.15 0.15 0.15 1"/>
          <body name="screen" pos="0.03 0 0.105" quat="0.5 0.5 0.5 0.5">
            <inertial mass="0.0672" pos="0 0 0" diaginertia="0.000109782 0.000322582 0.00043232"/>
            <geom name="screen" type="box" size="0.12 0.07 0.001" rgba="0.1 0.1 0.1 1"/>
          </body>
        </body>
        <body name="right_l1" pos="0.081 0.05 0.237" quat="0.5 -0.5 0.5 0.5" childclass="arm">
          <inertial mass="4.505" pos="-0.0030849 -0.026811 0.092521" quat="0.424888 0.891987 0.132364 -0.0794296"
                    diaginertia="0.0224339 0.0221624 0.0097097"/>
          <joint name="right_j1" axis="0 0 1" range="-3.8 1.25" damping="50"/>
          <geom name="right_l1_g1" type="sphere" size="0.07" pos="0 0 0.1225"/>
          <body name="right_l2" pos="0 -0.14 0.1425" quat="0.707107 0.707107 0 0">
            <inertial mass="1.745" pos="-0.00016044 -0.014967 0.13582" quat="0.707831 -0.0524761 0.0516007 0.702537"
                      diaginertia="0.0257928 0.025506 0.00292515"/>
            <joint name="right_j2" axis="0 0 1" range="-3.0426 3.0426" damping="25"/>
            <geom name="right_l2_g1" type="capsule" size="0.06 0.17" pos="0 0 0.08"/>
            <body name="right_l3" pos="0 -0.042 0.26" quat="0.707107 -0.707107 0 0">
              <inertial mass="2.5097" pos="-0.0048135 -0.0281 -0.084154" quat="0.902999 0.385391 -0.0880901 0.168247"
                        diaginertia="0.0102404 0.0096997 0.00369622"/>
              <joint name="right_j3" axis="0 0 1" range="-3.0439 3.0439" damping="25"/>
              <geom name="right_l3_g1" type="capsule" size="0.055 0.06" pos="0 0 -0.06"/>
              <body name="right_l4" pos="0 -0.125 -0.1265" quat="0.707107 0.707107 0 0">
                <inertial mass="3.613" pos="0 0 0.11" diaginertia="{_L4}"/>
                <joint name="right_j4" axis="0 0 1" range="-2.9761 2.9761"/>
                <geom name="right_l4_g1" type="capsule" size="0.045 0.15" pos="0 0 0.11"/>
                <body name="right_l5" pos="0 0.031 0.275" quat="0.707107 -0.707107 0 0">
                  <inertial mass="1.843" pos="0 0 0.05" diaginertia="{_L5}"/>
                  <joint name="right_j5" axis="0 0 1" range="-2.9761 2.9761"/>
                  <geom name="right_l5_g1" type="capsule" size="0.045 0.05" pos="0 0 0.05"/>
                  <body name="right_l6" pos="0 -0.11 0.1053" quat="0.0616248 0.06163 -0.704416 0.704416">
                    <inertial mass="0.833" pos="0 0.015 -0.01" diaginertia="{_L6}"/>
                    <joint name="right_j6" axis="0 0 1" range="-4.7124 4.7124"/>
                    <geom name="right_l6_g1" type="box" size="{_flat_disc_box(0.055, 0.025)}" pos="0 0.015 -0.01"/>
                    <body name="right_ee_attchment" pos="0 0 0.0245" quat="0.707107 0 0 0.707107">
                      {grip_site}{hand}
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def actuator_xml(gripper: str) -> str:
    """Position actuators on the 7 arm joints (and the two fingers for the "pick" gripper)."""
    lines = [
        f'    <position name="{j}" joint="{j}" class="arm" kp="{kp:g}" ctrlrange="{-c:g} {c:g}" '
        f'forcerange="{-f:g} {f:g}"/>'
        for j, kp, f, c in zip(ARM_JOINTS, ARM_KP, ARM_FORCE, ARM_CTRL)
    ]
    if gripper == "pick":
        lo, hi = FINGER_RANGE
        for j in ("rc_close", "lc_close"):
            lines.append(f'    <position name="{j}" joint="{j}" class="arm" kp="10000" ctrlrange="{lo} {hi}" '
                         'forcerange="-20 20"/>')
    return "  <actuator>\n" + "\n".join(lines) + "\n  </actuator>"


# Robot body pairs (and robot vs ground) that stay > 3 cm apart over the whole joint box: found with 1e5
# uniform joint samples plus local refinement, re-checked by tests/envs/test_sawyer_mjcf.py.
_ARM_FAR = (("base", "right_l1"), ("right_l0", "right_l2"), ("right_l0", "right_l3"), ("right_l1", "right_l3"),
            ("right_l1", "right_l4"), ("right_l2", "right_l4"), ("right_l3", "right_l5"), ("right_l3", "right_l6"),
            ("right_l3", "screen"))
_LINKS = tuple(f"right_l{i}" for i in range(1, 7))
_HAND_BODIES = {
    "claw": ("clawGripper", "rightclaw", "leftclaw"),
    "peg": ("clawGripper", "rightclaw", "leftclaw"),
    "pick": ("clawGripper", "right_gripper_base", "rightclaw", "leftclaw", "r_gripper_l_finger_tip",
             "r_gripper_r_finger_tip"),
}
# The claws/fingers of one hand never need to collide with each other: the passive claws only touch at
# full closure, and the original's Lift finger geoms had contype 0 (no finger-finger contacts).
_FINGER_PAIRS = {
    "claw": (("rightclaw", "leftclaw"),),
    "peg": (("rightclaw", "leftclaw"),),
    "pick": (("rightclaw", "leftclaw"), ("rightclaw", "r_gripper_r_finger_tip"),
             ("r_gripper_l_finger_tip", "leftclaw"), ("r_gripper_l_finger_tip", "r_gripper_r_finger_tip")),
}


def self_excludes(gripper: str) -> tuple[tuple[str, str], ...]:
    """Robot-robot and robot-ground body pairs removed from collision for `gripper`."""
    hand = _HAND_BODIES[gripper]
    # The wrist-side hand bodies cannot reach back to l3/l4 (l5 for the claws/fingers).
    hand_far = [(b, link) for b in hand for link in ("right_l3", "right_l4")]
    hand_far += [(b, "right_l5") for b in hand if b not in ("clawGripper", "right_gripper_base")]
    # Nothing but the 0.66-m peg reaches the ground (the shoulder is 1.27 m up, the arm ~1.1 m long).
    ground = [(b, "world") for b in _LINKS + hand]
    return _ARM_FAR + tuple(hand_far) + tuple(ground) + _FINGER_PAIRS[gripper]


def scene_xml(model: str, gripper: str, world: str, excludes: Iterable[tuple[str, str]] = (),
              cameras: str = "", iterations: int = 10, ls_iterations: int = 10, prune: bool = True) -> str:
    """A complete Sawyer MJCF: options, defaults, ground, arm, `world` (task bodies), excludes, actuators.

    Args:
      model: model name.
      gripper: gripper variant (see `arm_xml`).
      world: worldbody XML of the task's static scene and objects.
      excludes: body-name pairs whose contacts are never generated.
      cameras: worldbody XML of cameras.
      iterations / ls_iterations: Newton solver iterations (the original runs 50 at tolerance 1e-10).
      prune: add the robot/ground `self_excludes` and `excludes` (False keeps only the finger-finger
        exclusions: every pair the collision classes allow, for checking the pruning).
    """
    pairs = list(self_excludes(gripper)) + list(excludes) if prune else list(_FINGER_PAIRS[gripper])
    exclude = "\n".join(f'    <exclude body1="{a}" body2="{b}"/>' for a, b in pairs)
    return f"""<mujoco model="{model}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="Euler" cone="pyramidal" solver="Newton" iterations="{iterations}"
          ls_iterations="{ls_iterations}" tolerance="1e-8" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <map znear="0.01"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.8 0.8 0.8" rgb2="0.95 0.95 0.95" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="10 10" reflectance="0"/>
  </asset>
{DEFAULTS}
  <worldbody>
    <light pos="1.5 0.7 4" dir="0 -0.15 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <light pos="-2.5 -3.3 4" dir="0 -0.15 -1" diffuse="0.4 0.4 0.4" castshadow="false"/>
    <geom name="ground" class="world" type="plane" size="5 5 0.1" material="grid" rgba="1 1 1 1"/>
{cameras}{arm_xml(gripper)}
{world}
  </worldbody>
  <contact>
{exclude}
  </contact>
{actuator_xml(gripper)}
</mujoco>
"""


# ---- the lean simulation model (mopa_jax.envs.lean) ----------------------------------------------------
# Substitution: (geom a, geom b) -> the lean geom-name pairs that stand for this candidate pair.
Substitute = Callable[[GeomInfo, GeomInfo], list[tuple[str, str]]]


def _identity(a: GeomInfo, b: GeomInfo) -> list[tuple[str, str]]:
    return [(a.name, b.name)]


def sawyer_rule(substitute: Substitute = _identity, self_condim: int = 3, scene_condim: int = 3,
                object_condim: int = 6) -> PairRule:
    """The pair rule shared by the Sawyer tasks: `substitute`d geoms, and the condim of each pair by kind.

    Args:
      substitute: maps a candidate pair to the lean geom pairs that stand for it (default: itself).
      self_condim: robot-robot pairs (1 would make them frictionless).
      scene_condim: robot-static pairs (arm vs table, bin, ground). Friction kept (3): frictionless arm
        contacts with the Push tunnel roof moved the arm 0.019 rad from the full model over 100 random steps,
        vs 0.005 rad with friction.
      object_condim: cap on pairs with a manipulated object (default 6: none; dropping the claws' rolling
        friction (condim 4) moved the pushed cube 9 mm from the full model along the Push solution).
    """

    def rule(a: GeomInfo, b: GeomInfo) -> list[tuple[str, str, int]]:
        kinds = {a.kind, b.kind}
        full = max(a.condim, b.condim)
        condim = (min(full, object_condim) if "object" in kinds else min(full, self_condim) if kinds == {"robot"}
                  else min(full, scene_condim))
        return [(x, y, condim) for x, y in substitute(a, b)]

    return rule


def sawyer_lean_xml(full_xml: str, physics: LeanPhysics, objects: Iterable[str],
                    substitute: Substitute = _identity,
                    edit: Callable[[mujoco.MjSpec], None] | None = None, **rule_kw) -> str:
    """The lean MJCF of a Sawyer task (`objects`: the bodies whose subtrees are manipulated/movable)."""
    objects = tuple(objects)
    return lean_xml(full_xml, sawyer_rule(substitute, **rule_kw), physics,
                    kinds=lambda m: geom_kinds(m, "base", objects), edit=edit)


def capsule_claws(spec: mujoco.MjSpec) -> None:
    """Lean edit of the claw gripper: the claw bars and the palm become capsules of the same length and
    thickness (capsule-box has 2 contacts and a cheap collider; box-box has 4 and MJX's costliest)."""
    for name, axis in (("rightclaw_it", "x"), ("leftclaw_it", "x"), ("claw_palm", "y")):
        g = spec.geom(name)
        half = list(g.size)
        long = {"x": 0, "y": 1}[axis]
        radius = min(h for i, h in enumerate(half) if i != long)
        g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        g.size = [radius, half[long] - radius, 0.0]
        # Capsule axis is local z: turn it onto the bar's long axis.
        g.quat = [0.7071068, 0.0, 0.7071068, 0.0] if axis == "x" else [0.7071068, -0.7071068, 0.0, 0.0]


__all__ = ["contact_budget"]  # re-exported: the budget of any model, full or lean

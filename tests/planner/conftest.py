"""Shared planner fixtures: the 2D Push spec (built once per session), known queries, an independent re-check.

The queries were found by search on the push2d scene (arm start near zeros in the corridor between
obstacle1 and obstacle2, box in its reset region) and are asserted where they matter.
"""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from mopa_jax.planner.spec import AttachedObject, PlannerSpec

# A 2-link planar arm whose "hand" can carry a free box; a post stands where the carried box (but not the
# bare arm) sweeps when the shoulder turns from 0 to pi/2 with the elbow straight.
GRASP_XML = """
<mujoco model="grasp_arm">
  <compiler angle="radian"/>
  <option gravity="0 0 0"/>
  <worldbody>
    <body name="link1">
      <joint name="shoulder" type="hinge" axis="0 0 1" range="-3 3"/>
      <geom name="link1" type="capsule" fromto="0 0 0 0.3 0 0" size="0.01"/>
      <body name="link2" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="-2.6 2.6"/>
        <geom name="link2" type="capsule" fromto="0 0 0 0.3 0 0" size="0.01"/>
        <body name="hand" pos="0.3 0 0">
          <geom name="palm" type="box" size="0.005 0.04 0.02" pos="0.005 0 0"/>
        </body>
      </body>
    </body>
    <body name="box" pos="0.67 0 0">
      <freejoint name="box_free"/>
      <geom name="box" type="box" size="0.05 0.03 0.02"/>
    </body>
    <geom name="post" type="box" pos="0.4667 0.4667 0" size="0.02 0.02 0.05"/>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="session")
def push2d_spec() -> PlannerSpec:
    from mopa_jax.envs import make

    return make("push2d").planner_spec()


@pytest.fixture(scope="session")
def push2d_qpos(push2d_spec) -> np.ndarray:
    """(nq,) a reset-like push2d state: arm at zeros, target and box in the reset region."""
    model = mujoco.MjModel.from_xml_string(push2d_spec.mjcf_xml)
    qpos = model.qpos0.copy()
    for joint, value in (("target_x", -0.33), ("target_y", 0.15), ("box_x", -0.27), ("box_y", 0.17)):
        qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)]] = value
    return qpos


@pytest.fixture(scope="session")
def push2d_queries() -> SimpleNamespace:
    """Known robot-joint goals from the zero arm pose on push2d."""
    return SimpleNamespace(
        planned=np.array([-0.85, -0.02, -0.57, -0.73]),     # valid goal, straight line crosses obstacle2
        free=np.array([0.1, -0.5, 0.5, -0.5]),              # straight line free
        in_obstacle=np.array([-0.5, 0.0, 0.0, 0.0]),        # links 1-2 inside obstacle2
        enclosed=np.array([-1.0, 0.0, 0.0, 0.0]),           # free, but walled off for a nearly rigid arm
    )


@pytest.fixture(scope="session")
def rigid_arm_spec(push2d_spec) -> PlannerSpec:
    """push2d with joints 1-3 limited to +-0.05 rad: joint0 alone cannot swing past obstacles 1 and 2."""
    limits = np.array(push2d_spec.joint_limits, np.float64)
    limits[1:] = (-0.05, 0.05)
    return dataclasses.replace(push2d_spec, joint_limits=limits, time_limit=0.5)


@pytest.fixture(scope="session")
def grasp_spec() -> PlannerSpec:
    return PlannerSpec(mjcf_xml=GRASP_XML, robot_qpos_ids=(0, 1), joint_limits=np.array([[-3.0, 3.0], [-2.6, 2.6]]),
                       dq_step=0.1, contact_threshold=-0.001, attached=AttachedObject("box", "hand"),
                       ignored_body_pairs=(("box", "world"),), planner_range=0.2, time_limit=1.0)


def dense_violations(spec: PlannerSpec, qpos_full: np.ndarray, path: np.ndarray, step: float = 0.01,
                     carry: tuple[str, str] | None = None) -> list:
    """Contacts deeper than spec.contact_threshold (except ignored pairs) along `path` (n, dof), every `step` rad.

    A one-row path checks that state alone.
    Written with plain MuJoCo (`mj_forward`), independent of CollisionChecker. `carry` = (object body,
    gripper body) moves the object's free joint rigidly with the gripper, from their relative pose at
    path[0].
    """
    m = mujoco.MjModel.from_xml_string(spec.mjcf_xml)
    d = mujoco.MjData(m)
    gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
    ignored = {frozenset((gid(a), gid(b))) for a, b in spec.ignored_geom_pairs}
    for b1, b2 in spec.ignored_body_pairs:
        bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in (b1, b2)]
        ignored |= {frozenset((g1, g2)) for g1 in range(m.ngeom) for g2 in range(m.ngeom)
                    if m.geom_bodyid[g1] == bodies[0] and m.geom_bodyid[g2] == bodies[1]}
    ids = list(spec.robot_qpos_ids)
    rel = None
    if carry is not None:
        obj, grip = (mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in carry)
        adr = m.jnt_qposadr[m.body_jntadr[obj]]
        d.qpos[:] = qpos_full
        d.qpos[ids] = path[0]
        mujoco.mj_forward(m, d)
        r_grip = d.xmat[grip].reshape(3, 3)
        rel = (r_grip.T @ (d.xpos[obj] - d.xpos[grip]), r_grip.T @ d.xmat[obj].reshape(3, 3))
        ignored = {pair for pair in ignored if not any(m.geom_bodyid[g] == obj for g in pair)}
        ignored |= {frozenset((g1, g2)) for g1 in range(m.ngeom) for g2 in range(m.ngeom)
                    if m.geom_bodyid[g1] == obj and m.geom_bodyid[g2] == grip}
    bad = []
    path = np.asarray(path, np.float64)
    segments = list(zip(path[:-1], path[1:])) or [(path[0], path[0])]
    for a, b in segments:
        n = max(1, math.ceil(np.max(np.abs(b - a)) / step))
        for t in np.arange(n + 1) / n:
            d.qpos[:] = qpos_full
            d.qpos[ids] = a + t * (b - a)
            if rel is not None:
                mujoco.mj_kinematics(m, d)
                r_grip = d.xmat[grip].reshape(3, 3)
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, (r_grip @ rel[1]).ravel())
                d.qpos[adr:adr + 3] = d.xpos[grip] + r_grip @ rel[0]
                d.qpos[adr + 3:adr + 7] = quat
            mujoco.mj_forward(m, d)
            for c in d.contact:
                pair = frozenset((int(c.geom[0]), int(c.geom[1])))
                if c.dist <= spec.contact_threshold and pair not in ignored:
                    bad.append((tuple(d.qpos[ids]), [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in pair],
                                float(c.dist)))
    return bad


@pytest.fixture(scope="session")
def recheck():
    """The independent dense re-check, `dense_violations`."""
    return dense_violations

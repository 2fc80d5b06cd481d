"""Lean models (mopa_jax/envs/lean.py) against the full ones on CPU MuJoCo: the checks that need no MJX compile.

- 2D Push: no velocity ringing after a held step; closed-loop rows (each model follows its own feedback: random
  direct steps, pushing the box to the goal, pressing the pusher into an obstacle) compared on the whole
  observation, velocities included.
- Sawyer Assembly: the peg passes the hole bottom as far as in the full model (the lean tabletop leaves the
  socket corner open).
- Sawyer Lift: the finger stand-in capsules cover the finger boxes they replace, knuckles included.
- Contact budgets: a random policy pressing the grip site into each obstacle never touches with more contacts
  of one condim group than half the lean model's slots (`max_contact_points`).
- The CPU twin's reset runs the forward pass: a held first step keeps the arm within 1e-4 rad.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest

from mopa_jax.envs import make, push2d
from mopa_jax.gym import cpu_contact_force
from mopa_jax.envs.lean import contact_budget, uncapped
from mopa_jax.envs.sawyer import cpu_reset, cpu_step
from mopa_jax.envs.twin import twin_observe_reward

STEPS = 100
# 2D Push observation: cos q 0-3, sin q 4-7, box xy 8-9, joint velocities 10-13, box velocity 14-15, fingertip
# 16-17, goal 18-19.
PUSH2D_VEL = np.r_[10:16]
PUSH2D_POS_TOL, PUSH2D_VEL_TOL = 1e-3, 1e-3  # closed loop, 100 steps (measured: below 1e-6)
RING_TOL = 1e-3  # |q_dot| after a 0.05 rad step and a held step (full model: 7.5e-5; the 0.02 s model rang at 0.05)


@pytest.fixture(scope="module")
def push2d_pair():
    return make("push2d"), make("push2d", physics="full")


def _push2d_data(env, seed: int, behind_box: bool = False) -> mujoco.MjData:
    """A reset state of `env`; with `behind_box`, the arm moved (collision-free) to put the fingertip 7 cm behind
    the box on the box-goal line."""
    qpos, qvel = (np.asarray(x, np.float64) for x in env._init_qpos_qvel(jax.random.PRNGKey(seed)))
    d = mujoco.MjData(env.mj_model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(env.mj_model, d)
    if behind_box:
        box, goal = d.qpos[list(env.box_qpos)], d.qpos[list(env.target_qpos)]
        point = box - 0.07 * (goal - box) / np.linalg.norm(goal - box)
        rng = np.random.default_rng(seed)
        for _ in range(50):
            d.qpos[:4] = rng.uniform(-2.5, 2.5, 4)
            for _ in range(100):
                mujoco.mj_kinematics(env.mj_model, d)
                d.qpos[:4] = np.clip(d.qpos[:4] + 0.5 * env.dq_step * _fingertip_step(env, d, point), -2.9, 2.9)
            mujoco.mj_forward(env.mj_model, d)
            if np.linalg.norm(d.site_xpos[env.fingertip_site, :2] - point) < 2e-3 and d.ncon == 0:
                return d
        raise RuntimeError("no collision-free arm pose behind the box")
    return d


def test_push2d_lean_budget_and_planner_model(push2d_pair):
    lean, full = push2d_pair
    assert contact_budget(lean.mj_model)["rows"] <= 40 < contact_budget(full.mj_model)["rows"]
    assert lean.planner_spec().mjcf_xml == full.mjcf_xml
    assert lean.n_substeps * lean.mj_model.opt.timestep == pytest.approx(full.control_dt)


def test_push2d_lean_does_not_ring(push2d_pair):
    """A 0.05 rad step, then a step held where the joints are: the joint velocities settle (the explicit -20 q_dot
    controller term at 0.02 s had a per-substep eigenvalue of about -1.1 and kept a +-0.05 rad/s limit cycle)."""
    for env in push2d_pair:
        d = mujoco.MjData(env.mj_model)
        mujoco.mj_forward(env.mj_model, d)
        integral = push2d.cpu_step(env, d, d.qpos[:4] + 0.05, np.zeros(4))
        push2d.cpu_step(env, d, d.qpos[:4].copy(), integral)
        assert np.abs(d.qvel[:4]).max() < RING_TOL, (env.physics, d.qvel[:4])


def _fingertip_step(env, d: mujoco.MjData, point: np.ndarray) -> np.ndarray:
    """(4,) joint step (in units of dq_step, clipped) moving the fingertip site towards `point` (x, y)."""
    jac = np.zeros((3, env.mj_model.nv))
    mujoco.mj_jacSite(env.mj_model, d, jac, None, env.fingertip_site)
    dq = np.linalg.lstsq(jac[:2][:, env.robot_qvel_ids], point - d.site_xpos[env.fingertip_site, :2], rcond=None)[0]
    return np.clip(dq / env.dq_step, -1.0, 1.0)


def _policy(kind: str, env, d: mujoco.MjData, u: np.ndarray) -> np.ndarray:
    """The row's direct action from the model's own state: random `u`, push the box goal-wards, press obstacle 7."""
    if kind == "random":
        return u
    if kind == "push":
        box, goal = d.qpos[list(env.box_qpos)], d.qpos[list(env.target_qpos)]
        return np.clip(_fingertip_step(env, d, box + 0.03 * (goal - box) / np.linalg.norm(goal - box)) + 0.2 * u, -1, 1)
    obstacle = d.geom_xpos[env.mj_model.geom("obstacle7_geom").id, :2]
    return np.clip(_fingertip_step(env, d, obstacle) + 0.3 * u, -1, 1)


@pytest.mark.parametrize("kind", ["random", "push", "press"])
def test_push2d_lean_matches_full_model_closed_loop(kind, push2d_pair):
    """Each model follows its own feedback for 100 steps (targets from its own state); the whole observation stays
    within PUSH2D_POS_TOL (positions) / PUSH2D_VEL_TOL (velocities) of the full model's, and the box / obstacle
    rows do touch what they are meant to."""
    lean, full = push2d_pair
    u = np.random.default_rng(7).uniform(-1.0, 1.0, (STEPS, 4))
    obs, force, box = {}, {}, {}
    for env in (lean, full):
        d, integral = _push2d_data(env, seed=3, behind_box=kind == "push"), np.zeros(4)
        box0, rows, f = d.qpos[list(env.box_qpos)].copy(), [], []
        for t in range(STEPS):
            target = d.qpos[:4] + env.dq_step * _policy(kind, env, d, u[t])
            integral = push2d.cpu_step(env, d, target, integral)
            rows.append(np.asarray(twin_observe_reward(env, d)[0]))
            f.append(cpu_contact_force(env, d))
        obs[env], force[env] = np.array(rows), np.array(f)
        box[env] = np.linalg.norm(d.qpos[list(env.box_qpos)] - box0)
    err = np.abs(obs[lean] - obs[full])
    pos_err, vel_err = np.delete(err, PUSH2D_VEL, axis=1).max(), err[:, PUSH2D_VEL].max()
    print(f"push2d {kind}: observation positions {pos_err:.2e}, velocities {vel_err:.2e}; box moved "
          f"{box[full] * 1e3:.1f} mm; contact in {np.mean(force[full] > 0):.0%} of steps")
    if kind == "push":
        assert box[full] > 0.02
    if kind == "press":
        assert np.mean(force[full] > 0) > 0.3
    assert pos_err < PUSH2D_POS_TOL and vel_err < PUSH2D_VEL_TOL, (pos_err, vel_err)


# ---- Sawyer ---------------------------------------------------------------------------------------------------
HOLE_DEPTH_TOL = 0.002  # m: the peg's deepest reach down the hole, lean vs full (full: 47 mm below the mouth)


def test_assembly_peg_passes_the_hole_bottom_as_in_the_full_model():
    """Driven straight down the socket (IK poses of pegHead from 3 cm above the mouth to 6.5 cm below), the peg
    stops as deep in the lean model as in the full one: the lean tabletop leaves the socket corner open (a single
    merged box stopped it 28.6 mm down, the full model at 47 mm; success needs pegHead within 25 mm of
    hole_bottom, 20 mm down)."""
    from mopa_jax.envs.scripted import ASSEMBLY_AXES, _sweep

    depth = {}
    for physics in ("lean", "full"):
        env = make("sawyer_assembly", physics=physics)
        d = cpu_reset(env)
        hole = d.site_xpos[env.hole].copy()
        qpos = d.qpos.copy()
        poses = _sweep(env, qpos, "pegHead", np.array([hole + [0, 0, h] for h in np.arange(0.03, -0.0651, -0.005)]),
                       ASSEMBLY_AXES)
        qpos[env.robot_qpos_ids] = poses[0]
        d, reach = cpu_reset(env, qpos), []
        for pose in poses[1:] + [poses[-1]] * 4:
            cpu_step(env, d, pose)
            reach.append(d.site_xpos[env.hole, 2] - d.site_xpos[env.peg_head, 2])
        depth[physics] = max(reach)
    print(f"peg depth below the hole mouth: lean {depth['lean'] * 1e3:.1f} mm, full {depth['full'] * 1e3:.1f} mm")
    assert depth["full"] > 0.04
    assert abs(depth["lean"] - depth["full"]) < HOLE_DEPTH_TOL, depth


def _inside(m: mujoco.MjModel, d: mujoco.MjData, g: int, p: np.ndarray, pad: float = 0.0) -> np.ndarray:
    """(n,) bool: world points `p` (n, 3) inside box or capsule geom `g` grown by `pad`."""
    local = (p - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
    size = m.geom_size[g]
    if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
        return np.all(np.abs(local) <= size + pad + 1e-9, axis=-1)
    axial = np.clip(local[:, 2], -size[1], size[1])
    return np.linalg.norm(local - np.stack([0 * axial, 0 * axial, axial], -1), axis=-1) <= size[0] + pad + 1e-9


FINGER_COVER, FINGER_EXCESS = 0.85, 0.0036  # of each box inside (edges rounded off); stand-ins at most 3.6 mm out


def test_lift_finger_stand_ins_cover_the_finger_boxes():
    """The lean finger capsules (against everything but the can) cover every finger box they replace, the knuckle
    boxes included (measured 87-92 %, the box edges rounded off; the single capsule per finger left 88 % of the
    knuckle box `l_finger_g1` uncovered), and stick out of the boxes by
    at most FINGER_EXCESS (the stated 2.5 / 3.5 mm of `sawyer_lift._lean_edit`)."""
    from mopa_jax.envs.sawyer_lift import _FINGER_LEAN

    env = make("sawyer_lift")
    m = env.mj_model
    d = cpu_reset(env)
    rng = np.random.default_rng(0)
    for box_name in _FINGER_LEAN:
        b = m.geom(box_name).id
        pts = d.geom_xpos[b] + (rng.uniform(-1, 1, (4000, 3)) * m.geom_size[b]) @ d.geom_xmat[b].reshape(3, 3).T
        stand_ins = {_FINGER_LEAN[n] for n in _FINGER_LEAN if m.geom(n).bodyid == m.geom(box_name).bodyid} | {
            _FINGER_LEAN[box_name]}
        covered = np.any([_inside(m, d, m.geom(s).id, pts) for s in stand_ins], axis=0).mean()
        print(f"{box_name}: {covered:.1%} inside {sorted(stand_ins)}")
        assert covered >= FINGER_COVER, (box_name, covered)
    for side in ("l", "r"):
        boxes = [m.geom(n).id for n in _FINGER_LEAN if n.startswith(side)]
        for s in {v for k, v in _FINGER_LEAN.items() if k.startswith(side)}:
            g = m.geom(s).id
            r, h = m.geom_size[g][:2]
            pts = d.geom_xpos[g] + (rng.uniform(-1, 1, (4000, 3)) * [r, r, h + r]) @ d.geom_xmat[g].reshape(3, 3).T
            pts = pts[_inside(m, d, g, pts)]
            assert np.any([_inside(m, d, b, pts, FINGER_EXCESS) for b in boxes], axis=0).all(), s


# The obstacles each task's budget check presses the grip site into (`test_lean.press_u`).
PRESS_OBSTACLES = {"sawyer_push": ("bin_roof", "bin_side_left", "bin_floor", "table_top"),
                   "sawyer_lift": ("bin_wall_north", "bin_wall_east", "bin_wall_west", "bin_floor"),
                   "sawyer_assembly": ("0_part0_top", "2_part2_top", "socket0", "table_collision")}


@pytest.mark.parametrize("name", ["sawyer_push", "sawyer_lift", "sawyer_assembly"])
def test_contact_budget_covers_pressing_into_every_obstacle(name):
    """The worst case the budget is sized from: a random policy pressing the grip site into each obstacle for 100
    steps (CPU MuJoCo, the lean model without its caps). Touching contacts per condim group, at any substep, stay
    at or below half the lean model's `max_contact_points` (MJX's colliders may report more contacts per pair
    than CPU MuJoCo's; tests/envs/test_lean.py checks the MJX count on a pressing row)."""
    from test_lean import press_u

    env = make(name)
    m = uncapped(env.mj_model)
    slots = env.physics.max_contact_points
    peak: dict[int, int] = {}
    for k, geom in enumerate(PRESS_OBSTACLES[name]):
        d, rng = cpu_reset(env), np.random.default_rng(k)
        point = d.geom_xpos[env.mj_model.geom(geom).id].copy()
        for _ in range(STEPS):
            u = press_u(env, m, d, point, rng)
            ctrl = env.cpu_ctrl(d, np.concatenate([d.qpos[env.robot_qpos_ids] + env.dq_step * u,
                                                   np.zeros(env.gripper_dim)]))
            for _ in range(env.n_substeps):
                d.ctrl[: env.n_ctrl] = ctrl
                d.qfrc_applied[:] = 0.0
                d.qfrc_applied[env.robot_qvel_ids] = d.qfrc_bias[env.robot_qvel_ids]
                mujoco.mj_step(m, d)
                dims = [int(d.contact[i].dim) for i in range(d.ncon) if d.contact[i].dist < d.contact[i].includemargin]
                for dim in set(dims):
                    peak[dim] = max(peak.get(dim, 0), dims.count(dim))
            d.qpos[env.robot_qpos_ids] = np.clip(d.qpos[env.robot_qpos_ids], *env.joint_limits.T)
            mujoco.mj_kinematics(m, d)
    print(f"{name}: peak touching contacts per condim group {peak}, slots per group {slots}")
    assert peak and max(peak.values()) <= slots // 2, (peak, slots)


@pytest.mark.parametrize("name", ["sawyer_push", "sawyer_lift", "sawyer_assembly"])
def test_cpu_twin_reset_holds_for_one_step(name):
    """`cpu_reset` runs the forward pass (the original's `sim.forward()`), so the first step's bias compensation
    holds the arm: one step at the reset targets moves no joint more than 1e-4 rad."""
    env = make(name)
    d = cpu_reset(env)
    q0 = d.qpos[env.robot_qpos_ids].copy()
    cpu_step(env, d, np.concatenate([q0, np.zeros(env.gripper_dim)]))
    assert np.abs(d.qpos[env.robot_qpos_ids] - q0).max() < 1e-4


"""Scripted sanity solutions of the Sawyer tasks and 2D Reach (host side, CPU twin): IK poses, planner paths, replay.

`scripted_solution(env, qpos)` builds a joint-space solution the way a MoPA policy could produce one: a
motion-planner path (the project's `MotionPlanner`) from the start to a pre-contact pose found by IK on the
CPU twin, then direct steps of at most dq_step (or dq_step / 2) per joint for the contact-rich part:
- Sawyer Push: claws 35 deg down along +x, sweep the right claw tip from x 0.85 to 1.01 through the tunnel;
- Sawyer Lift: fingers down above the can, open, descend, close, lift the can 40 cm;
- Sawyer Assembly: peg vertical 10 cm above the hole, then down to 2 cm below the hole mouth;
- 2D Reach: the fingertip on the goal (IK), reached by one planner path round the wall's end.
`run_cpu` replays the targets on the CPU twin (same controller as the MJX env) and evaluates the env's own
reward; the tests use it to show each task can be solved, and replay the same targets through MJX (slow).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from mopa_jax.envs.sawyer import SawyerEnv
from mopa_jax.envs.sawyer_lift import CAN_YAW


@dataclass(frozen=True)
class IKResult:
    """IK answer: `q` (7,) arm joints, residual position error (m) and worst axis error (rad)."""

    q: np.ndarray
    pos_error: float
    axis_error: float


# (body name, axis in the body frame, world direction[, weight]); weight < 1 marks a soft preference that
# does not count in `IKResult.axis_error`.
AxisConstraint = tuple


def solve_ik(env: SawyerEnv, qpos: np.ndarray, site: str, pos: np.ndarray,
             axes: tuple[AxisConstraint, ...] = (), rot_weight: float = 0.3, stay: float = 0.0) -> IKResult:
    """Arm joints putting `site` at `pos` (3,) and each constrained body axis along its world direction.

    Bounded nonlinear least squares (scipy's trust-region reflective solver) on the CPU twin's kinematics,
    so the joint limits are respected exactly.

    Args:
      env: the task (its CPU twin is used; other qpos entries stay as in `qpos`).
      qpos: (nq,) start state.
      site / pos: site name and its world target.
      axes: orientation constraints (body, local axis, world direction[, weight]).
      rot_weight: metres of position error one unit of axis error is worth.
      stay: metres of error one radian away from the start is worth (keeps a sweep's poses close).
    Returns:
      An `IKResult` (axis_error is the worst hard constraint's angle, rad).
    """
    from scipy.optimize import least_squares

    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site)
    cons = [(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, c[0]), np.asarray(c[1], float),
             np.asarray(c[2], float) / np.linalg.norm(c[2]), float(c[3]) if len(c) > 3 else 1.0) for c in axes]
    qi = env.robot_qpos_ids
    lo, hi = env.joint_limits[:, 0].astype(float), env.joint_limits[:, 1].astype(float)

    def axes_now():
        return [(d.xmat[b].reshape(3, 3) @ local, world, w) for b, local, world, w in cons]

    def residual(q):
        d.qpos[qi] = q
        mujoco.mj_kinematics(m, d)
        res = [d.site_xpos[sid] - pos]
        res += [rot_weight * w * (a - world) for a, world, w in axes_now()]
        res.append(stay * (q - x0))
        return np.concatenate(res)

    x0 = np.clip(np.asarray(qpos, float)[qi], lo + 1e-6, hi - 1e-6)
    sol = least_squares(residual, x0, bounds=(lo, hi), xtol=1e-10, ftol=1e-10, max_nfev=400)
    residual(sol.x)
    hard = [float(np.arccos(np.clip(a @ world, -1.0, 1.0))) for a, world, w in axes_now() if w >= 1.0]
    return IKResult(q=sol.x.copy(), pos_error=float(np.linalg.norm(d.site_xpos[sid] - pos)),
                    axis_error=max(hard, default=0.0))


def colliding_pairs(env: SawyerEnv, qpos: np.ndarray) -> list[tuple[str, str, float]]:
    """Contacts at `qpos` (nq,) deeper than the planner threshold, except the task's ignored body pairs."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    spec = env.planner_spec()
    ignored = {frozenset(p) for p in spec.ignored_body_pairs}
    out = []
    for c in d.contact[: d.ncon]:
        b1, b2 = (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[g]) for g in (c.geom1, c.geom2))
        if c.dist <= spec.contact_threshold and frozenset((b1, b2)) not in ignored:
            out.append((mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom1),
                        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, c.geom2), float(c.dist)))
    return out


def solve_ik_free(env: SawyerEnv, qpos: np.ndarray, site: str, pos: np.ndarray,
                  axes: tuple[AxisConstraint, ...] = (), restarts: int = 30, seed: int = 0,
                  tol: float = 2e-3) -> IKResult:
    """`solve_ik` from `qpos`, then from random arm starts, until a solution is collision-free and precise.

    Raises:
      RuntimeError: no collision-free solution within `restarts` random starts.
    """
    rng = np.random.default_rng(seed)
    start = np.array(qpos, np.float64)
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    for attempt in range(restarts + 1):
        if attempt:
            start[env.robot_qpos_ids] = rng.uniform(lo, hi)
        r = solve_ik(env, start, site, pos, axes)
        q = np.array(qpos, np.float64)
        q[env.robot_qpos_ids] = r.q
        if r.pos_error < tol and r.axis_error < 0.05 and not colliding_pairs(env, q):
            return r
    raise RuntimeError(f"no collision-free IK solution for {site} at {pos} in {restarts} restarts")


def interpolate(q0: np.ndarray, q1: np.ndarray, dq_step: float) -> np.ndarray:
    """(n, 7) waypoints from q0 (excluded) to q1 (included), no joint moving more than `dq_step` per step."""
    n = max(1, int(np.ceil(np.abs(q1 - q0).max() / dq_step - 1e-9)))
    return q0 + (np.arange(1, n + 1)[:, None] / n) * (q1 - q0)


def dense_path(path: np.ndarray, resolution: float) -> np.ndarray:
    """(n, 7) states along the polyline `path` with at most `resolution` rad (Euclidean) between neighbours."""
    out = [path[:1]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / resolution)))
        out.append(a + (np.arange(1, n + 1)[:, None] / n) * (b - a))
    return np.concatenate(out)


def plan_to(env: SawyerEnv, qpos: np.ndarray, goal: np.ndarray, seed: int = 0, time_limit: float = 5.0,
            contact_threshold: float | None = None):
    """The project's MotionPlanner answer (a `PlanResult`) from `qpos` (nq,) to the arm goal (dof,); `contact_threshold`
    replaces the task's (a positive one keeps that clearance)."""
    import dataclasses

    from mopa_jax.planner import MotionPlanner

    spec = env.planner_spec()
    if contact_threshold is not None:
        spec = dataclasses.replace(spec, contact_threshold=contact_threshold)
    return MotionPlanner(spec, time_limit=time_limit, seed=seed).plan(qpos, goal)


@dataclass(frozen=True)
class Phase:
    """Consecutive env targets: `waypoints` (n, 7) arm joints, the same raw `gripper` command for each."""

    name: str
    waypoints: np.ndarray
    gripper: float = 0.0


def targets_of(env: SawyerEnv, phases: list[Phase]) -> np.ndarray:
    """(steps, action_size) env targets of `phases`, in order."""
    rows = []
    for ph in phases:
        for w in ph.waypoints:
            rows.append(np.concatenate([w, [ph.gripper] * env.gripper_dim]))
    return np.array(rows, np.float32)


def _hold(q: np.ndarray, steps: int) -> np.ndarray:
    return np.repeat(q[None], steps, axis=0)


def _sweep(env: SawyerEnv, qpos: np.ndarray, site: str, points: np.ndarray, axes) -> list[np.ndarray]:
    """IK poses along `points` (k, 3): a collision-free first pose, then each seeded by the previous one."""
    cur = np.array(qpos, np.float64)
    cur[env.robot_qpos_ids] = solve_ik_free(env, cur, site, points[0], axes).q
    poses = [cur[env.robot_qpos_ids].copy()]
    for p in points[1:]:
        cur[env.robot_qpos_ids] = solve_ik(env, cur, site, p, axes, stay=0.01).q
        poses.append(cur[env.robot_qpos_ids].copy())
    return poses


def _direct(poses: list[np.ndarray], start: np.ndarray, dq_step: float) -> np.ndarray:
    """Direct-execution waypoints through `poses`, each step within dq_step per joint."""
    out, cur = [], start
    for p in poses:
        out.append(interpolate(cur, p, dq_step))
        cur = p
    return np.concatenate(out)


# ---- task solutions (approach pose -> planner path -> direct contact phase) --------------------------
PUSH_TILT = np.radians(35.0)  # claws point along +x, 35 deg down, claw pair side by side (y)
PUSH_AXES = (("clawGripper", [1, 0, 0], [np.cos(PUSH_TILT), 0.0, -np.sin(PUSH_TILT)]),
             ("clawGripper", [0, 1, 0], [0.0, 1.0, 0.0]))
# Fingers down, closing axis square to the can box's faces (the box's yaw is `sawyer_lift.CAN_YAW`).
LIFT_AXES = (("right_gripper_base", [0, 0, 1], [0.0, 0.0, -1.0]),
             ("right_gripper_base", [0, 1, 0], [np.cos(CAN_YAW), np.sin(CAN_YAW), 0.0]))
ASSEMBLY_AXES = (("peg", [0, 0, 1], [0.0, 0.0, 1.0]),)
REACH2D_IK_SEED = np.array([0.9, 0.7, -0.9, -1.0])


def contact_poses(env: SawyerEnv, qpos: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """(approach pose (7,), contact-phase IK poses) for the task at state `qpos` (nq,)."""
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(env.mj_model, d)
    if env.name == "sawyer_push":
        # Right claw tip from 7 cm behind the cube to 9 cm past its start, 0.5 cm above its centre.
        cube = d.xpos[env.cube_body]
        points = [np.array([x, cube[1] + 0.0175, cube[2] + 0.005]) for x in np.arange(0.85, 1.015, 0.02)]
        poses = _sweep(env, qpos, "right_eef", points, PUSH_AXES)
    elif env.name == "sawyer_lift":
        can = d.xpos[env.can_body]
        # Above the can, down to it, then up in 5-cm steps (each IK seeded by the last keeps the path short).
        points = [can + [0, 0, h] for h in (0.12, 0.06, 0.005) + tuple(np.arange(0.05, 0.401, 0.05))]
        poses = _sweep(env, qpos, "grip_site", points, LIFT_AXES)
    elif env.name == "reach2d":
        # The fingertip on the goal: one pose above the wall, reached by the planner (no contact phase).
        # Seeded from a pose above the wall with the arm bent back to the goal (~1 rad per joint from the start).
        goal = np.array([*qpos[list(env.target_qpos)], d.site_xpos[env.fingertip_site][2]])
        seeded = np.array(qpos, np.float64)
        seeded[env.robot_qpos_ids] = REACH2D_IK_SEED
        return solve_ik_free(env, seeded, "fingertip", goal).q, []
    elif env.name == "sawyer_assembly":
        hole = d.site_xpos[env.hole]
        points = [hole + [0, 0, h] for h in (0.10, 0.06, 0.03, 0.0, -0.02)]
        poses = _sweep(env, qpos, "pegHead", points, ASSEMBLY_AXES)
    else:
        raise ValueError(f"no scripted solution for task {env.name!r}")
    return poses[0], poses[1:]


def scripted_phases(env: SawyerEnv, qpos: np.ndarray, approach_path: np.ndarray) -> list[Phase]:
    """The phases of the scripted solution from `qpos`, given the approach path (n, 7) to the approach pose."""
    approach, rest = contact_poses(env, qpos)
    step = env.dq_step
    if env.name == "sawyer_lift":
        (mid, grasp), lift = rest[:2], rest[2:]
        # Fingers keep their planned (start) opening on the way in, and open only above the can.
        return [Phase("approach", approach_path[1:], 0.0), Phase("open", _hold(approach, 3), -1.0),
                Phase("descend", _direct([mid, grasp], approach, 0.5 * step), -1.0),
                Phase("open_wait", _hold(grasp, 3), -1.0), Phase("close", _hold(grasp, 3), 1.0),
                Phase("lift", _direct(lift, grasp, step), 1.0), Phase("hold", _hold(lift[-1], 3), 1.0)]
    if not rest:
        return [Phase("approach", approach_path[1:]), Phase("hold", _hold(approach, 4))]
    return [Phase("approach", approach_path[1:]), Phase("settle", _hold(approach, 3)),
            Phase("contact", _direct(rest, approach, 0.5 * step)), Phase("hold", _hold(rest[-1], 4))]


def scripted_solution(env: SawyerEnv, qpos: np.ndarray, seed: int = 0, time_limit: float = 5.0):
    """(targets (steps, action_size), approach `PlanResult`) of the scripted solution from `qpos` (nq,).

    Raises:
      RuntimeError: the planner found no path to the approach pose.
    """
    approach, _ = contact_poses(env, qpos)
    # 2D Reach: 1 cm of clearance, so that the servo's lag behind the path does not catch the arm on the wall.
    plan = plan_to(env, qpos, approach, seed=seed, time_limit=time_limit,
                   contact_threshold=0.01 if env.name == "reach2d" else None)
    if not plan.success:
        raise RuntimeError(f"{env.name}: no approach path ({plan.status}: {plan.reason})")
    return targets_of(env, scripted_phases(env, qpos, plan.path)), plan


def run_cpu(env: SawyerEnv, qpos: np.ndarray, targets: np.ndarray) -> tuple[mujoco.MjData, list[dict]]:
    """Replay (steps, action_size) `targets` on the CPU twin from `qpos`; per step reward, success, terms."""
    if env.name == "reach2d":
        from mopa_jax.envs.reach2d import cpu_reset, cpu_reward, cpu_step
    else:
        from mopa_jax.envs.sawyer import cpu_reset, cpu_reward, cpu_step

    d = cpu_reset(env, qpos)
    log = []
    for t in targets:
        cpu_step(env, d, t)
        log.append(cpu_reward(env, d))
        if log[-1]["success"]:
            break
    return d, log

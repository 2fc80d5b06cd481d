"""The lean MJX models (mopa_jax/envs/lean.py) against CPU MuJoCo on the full model.

One MJX rollout per Sawyer task at the shared batch shape (tests/envs/conftest.py), one row each: 0 the scripted
solution, 1 random direct steps closed loop (each model's target q + dq_step u from its own joints, the same u),
2 a planned path to a random goal, 3 a random policy pressing the grip site into an obstacle (`PRESS_GEOM`; the
full model's targets). Rows 0, 2 and 3 run the same absolute targets on CPU MuJoCo with the full model (the
original collision semantics, Euler at 0.002 s x 75 substeps). Tolerances, and why:
- arm joints 0.02 rad on the open-loop rows 0 and 2: the std of the reset noise on every joint, so the lean
  model's deviation is smaller than the spread the task already randomises over. Sawyer Lift's scripted
  solution gets 0.05 rad: its approach path brushes a bin wall, where the full model itself moves 0.10 rad
  between 10 and 50 Newton iterations (mopa_jax/envs/sawyer.py). Object positions 5 mm: a fifth of the
  tightest success radius (Assembly, 25 mm).
- the whole observation on rows 0 and 2: positions as the arm joints; velocities 0.3 rad/s (`QVEL_TOL`; the
  servo is mid-transient at the end of a step, and the lean implicit 0.01 s step differs most there).
- rows 1 and 3, where the arm hits the scene and the errors accumulate (row 1 never re-synchronises the two
  models): arm joints within 0.1 rad over 100+ steps; row 3's objects are not compared (the furniture is shoved
  at random).
- row 3 (collision-heavy): episode-mean robot contact force within 30 % of the full model's (relative only),
  deepest penetration below `lean.SOFT_CONTACT_DEPTH` (4 mm).
- the scripted solution succeeds within 3 env steps of the full model's success step; its episode-mean robot
  contact force (Push, Lift) within 25 % (+ 0.05 N); no contact-budget overflow on any row.
- a step held at the reset pose moves the arm less than 1e-4 rad (reset runs the forward pass).
Measured (MJX lean vs CPU full, shared 2-core machine, 2026-12-20), arm rad / objects mm / observation velocity
rad/s per row 0-3: Push 0.0012 / 0.0060 / 0.0015 / 0.0022 rad, 2.2 / 0.5 / 0.5 / 0.5 mm, 0.008 / 0.109 / 0.005 /
0.026; Lift 0.030 / 0.0063 / 0.0010 / 0.022, 0.7 / 0.03 / 0.03 / 0.03, 0.16 / 0.10 / 0.005 / 0.10; Assembly
0.0014 / 0.033 / 0.0015 / 0.0094, 0.4 / 2.2 / 0.2 / 25, 0.010 / 0.057 / 0.006 / 0.18. Pressing rows: contact force
lean / full 30.8 / 30.3 N (Push), 81.1 / 79.6 N (Lift), 3.99 / 3.71 N (Assembly); deepest penetration 0.23 / 0.67,
1.43 / 0.14, 1.55 / 0.10 mm. Scripted contact force Push 0.131 / 0.090 N, Lift 14.3 / 16.7 N. Held reset step:
at most 2.4e-7 rad (Sawyer Push: 6.0e-3 before the reset ran the forward pass).
"""

from __future__ import annotations

import mujoco
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.envs import make
from mopa_jax.gym import cpu_contact_force
from mopa_jax.envs.lean import contact_budget
from mopa_jax.envs.sawyer import cpu_reset, cpu_reward, cpu_step
from mopa_jax.envs.scripted import colliding_pairs, plan_to, scripted_solution
from mopa_jax.envs.twin import twin_observe_reward

SAWYER = ("sawyer_push", "sawyer_lift", "sawyer_assembly")
ARM_TOL, LIFT_SCRIPTED_ARM_TOL, SUCCESS_STEPS = 0.02, 0.05, 3
OBJECT_TOL, CLOSED_LOOP_ARM_TOL, PRESS_ARM_TOL = 0.005, 0.1, 0.1
# Joint velocities (rad/s) at the end of a step, open-loop rows: the servo is mid-transient there (a 0.05 rad step
# peaks near 0.5 rad/s), and the lean model's implicit 0.01 s step differs most there.
QVEL_TOL = 0.3
FORCE_REL, FORCE_ABS = 0.25, 0.05
PRESS_FORCE_REL = 0.3
MIN_STEPS = 100
# The obstacle each task's collision-heavy row presses the grip site into.
PRESS_GEOM = {"sawyer_push": "bin_roof", "sawyer_lift": "bin_wall_west", "sawyer_assembly": "2_part2_top"}
OPEN_LOOP_ROWS, CLOSED_LOOP_ROW, PRESS_ROW = (0, 2), 1, 3


def _free_positions(m: mujoco.MjModel) -> np.ndarray:
    """qpos indices of the positions of every free joint (the manipulated objects)."""
    adr = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return np.array([a + i for a in adr for i in range(3)], int)


def _velocity_obs(env) -> np.ndarray:
    """Observation entries that are velocities (Sawyer `robot_obs`: joint_vel 7-13, gripper_qvel 16-17)."""
    return np.r_[7:14, 16:18]


def press_u(env, m: mujoco.MjModel, d: mujoco.MjData, point: np.ndarray, rng: np.random.Generator,
            noise: float = 0.3) -> np.ndarray:
    """(dof,) a random policy pressing the grip site into `point`: the joint step towards it (least squares on
    the site Jacobian, in units of dq_step, clipped to [-1, 1]) plus U(+-noise)."""
    jac = np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jac, None, env.grip_site)
    dq = np.linalg.lstsq(jac[:, env.robot_qvel_ids], point - d.site_xpos[env.grip_site], rcond=None)[0]
    return np.clip(np.clip(dq / env.dq_step, -1.0, 1.0) + noise * rng.uniform(-1.0, 1.0, env.dof), -1.0, 1.0)


def press_targets(full, qpos: np.ndarray, geom: str, seed: int, steps: int) -> np.ndarray:
    """(steps, action_size) absolute targets of `press_u` into `geom`'s centre, closed loop on the full model."""
    d, rng, out = cpu_reset(full, qpos), np.random.default_rng(seed), []
    point = d.geom_xpos[full.mj_model.geom(geom).id].copy()
    for _ in range(steps):
        u = press_u(full, full.mj_model, d, point, rng)
        out.append(np.concatenate([d.qpos[full.robot_qpos_ids] + full.dq_step * u, np.zeros(full.gripper_dim)]))
        cpu_step(full, d, out[-1])
    return np.array(out, np.float32)


def _planned_targets(env, qpos: np.ndarray, seed: int) -> np.ndarray:
    """Waypoints (n, action_size) of a planned path from `qpos` to a random collision-free goal."""
    rng = np.random.default_rng(seed)
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    for _ in range(200):
        goal = np.clip(qpos[env.robot_qpos_ids] + rng.uniform(-0.8, 0.8, env.dof), lo, hi)
        q = qpos.copy()
        q[env.robot_qpos_ids] = goal
        if colliding_pairs(env, q):
            continue
        plan = plan_to(env, qpos, goal, seed=seed, time_limit=5.0)
        if plan.success and len(plan.path) > 5:
            return np.concatenate([plan.path[1:], np.zeros((len(plan.path) - 1, env.gripper_dim))], 1)
    raise RuntimeError("no planned path to a random goal")


def _pad(targets: np.ndarray, steps: int) -> np.ndarray:
    return np.concatenate([targets, np.repeat(targets[-1:], steps - len(targets), 0)])[:steps].astype(np.float32)


def _closed_loop(env, q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The random direct action's absolute target from the model's own joints `q`: q + dq_step u (+ gripper u)."""
    return np.concatenate([q + env.dq_step * u[: env.dof], u[env.dof:]]).astype(np.float32)


def _cpu_rollout(env, qpos: np.ndarray, targets: np.ndarray, closed_loop: bool = False) -> dict:
    """CPU rollout of `targets` (absolute; with `closed_loop`, random actions u turned into targets from the
    rollout's own state): per step qpos, observation, robot contact force, deepest penetration, first success."""
    d, qs, obs, force, depth, success = cpu_reset(env, qpos), [], [], [], [], None
    for i, t in enumerate(targets):
        cpu_step(env, d, _closed_loop(env, d.qpos[env.robot_qpos_ids], t) if closed_loop else t)
        qs.append(d.qpos.copy())
        obs.append(np.asarray(twin_observe_reward(env, d)[0]))
        force.append(cpu_contact_force(env, d))
        depth.append(max([-d.contact[k].dist for k in range(d.ncon)], default=0.0))
        if success is None and cpu_reward(env, d)["success"]:
            success = i
    return {"qpos": np.array(qs), "obs": np.array(obs), "force": np.array(force), "depth": np.array(depth),
            "success": success}


@pytest.fixture(scope="module")
def lean_vs_full(get_compiled):
    """Per Sawyer task: (env, full env, CPU full-model rollouts per row, MJX lean rollout of the batch). Rows: 0 the
    scripted solution, 1 random direct steps closed loop (each model's targets from its own joints), 2 a planned
    path, 3 a random policy pressing the grip site into `PRESS_GEOM` (the full model's targets)."""
    cache = {}

    def run(name):
        if name in cache:
            return cache[name]
        c = get_compiled(name)
        env, full = c.env, make(name, physics="full")
        qpos = cpu_reset(full).qpos.copy()
        scripted, _ = scripted_solution(env, qpos, seed=0)
        steps = max(len(scripted), MIN_STEPS)
        u = np.random.default_rng(1).uniform(-1.0, 1.0, (steps, full.action_size)).astype(np.float32)
        rows = [_pad(scripted, steps), u, _pad(_planned_targets(env, qpos, 2), steps),
                press_targets(full, qpos, PRESS_GEOM[name], 3, steps)]
        ref = [_cpu_rollout(full, qpos, r, closed_loop=i == CLOSED_LOOP_ROW) for i, r in enumerate(rows)]
        s = c.with_qpos(c.reset_seed(0), np.repeat(qpos[None], c.batch, 0))
        out = {k: [] for k in ("qpos", "obs", "success", "force", "overflow", "active", "depth")}
        for t in range(steps):
            targets = np.stack(rows, 0)[:, t]
            q = np.asarray(s.mjx_data.qpos[CLOSED_LOOP_ROW, env.robot_qpos_ids])
            targets[CLOSED_LOOP_ROW] = _closed_loop(env, q, rows[CLOSED_LOOP_ROW][t])
            s = c.step(s, jnp.asarray(targets))
            contact = s.mjx_data._impl.contact
            out["qpos"].append(np.asarray(s.mjx_data.qpos))
            out["obs"].append(np.asarray(s.final_obs))
            out["success"].append(np.asarray(s.success))
            out["force"].append(np.asarray(s.contact_force))
            out["overflow"].append(np.asarray(s.contact_overflow))
            out["active"].append(np.asarray(contact.dist < contact.includemargin).sum(-1))
            out["depth"].append(np.maximum(-np.asarray(contact.dist), 0.0).max(-1))
        cache[name] = (env, full, ref, {k: np.array(v) for k, v in out.items()})
        return cache[name]

    return run


@pytest.mark.parametrize("name", SAWYER)
def test_lean_model_matches_full_model(name, lean_vs_full):
    """(a) scripted success, (b) joint/object trajectories and the whole observation (velocities included) on the
    open-loop rows, (c) the accumulated joint error of the closed-loop and the pressing rows, (d) the contact
    budget never overflows, even with the arm pressed into an obstacle."""
    env, full, ref, lean = lean_vs_full(name)
    arm, obj, vel = env.robot_qpos_ids, _free_positions(full.mj_model), _velocity_obs(env)
    s_ref = ref[0]["success"]
    assert s_ref is not None
    s_lean = int(np.argmax(lean["success"][:, 0])) if lean["success"][:, 0].any() else None
    assert s_lean is not None and abs(s_lean - s_ref) <= SUCCESS_STEPS, (s_lean, s_ref)
    for row, r in enumerate(ref):
        n = min(s_ref, s_lean) if row == 0 else len(r["qpos"])  # the scripted row auto-resets at success
        arm_err = np.abs(lean["qpos"][:n, row][:, arm] - r["qpos"][:n][:, arm]).max()
        obj_err = np.abs(lean["qpos"][:n, row][:, obj] - r["qpos"][:n][:, obj]).max()
        obs_err = np.abs(lean["obs"][:n, row] - r["obs"][:n])
        pos_err, vel_err = np.delete(obs_err, vel, axis=1).max(), obs_err[:, vel].max()
        print(f"{name} row {row}: arm {arm_err:.4f} rad, objects {obj_err * 1e3:.2f} mm, observation positions "
              f"{pos_err:.4f}, velocities {vel_err:.3f} (median {np.median(obs_err[:, vel]):.4f})")
        if row in OPEN_LOOP_ROWS:
            tol = LIFT_SCRIPTED_ARM_TOL if (name, row) == ("sawyer_lift", 0) else ARM_TOL
            assert arm_err < tol and obj_err < OBJECT_TOL, (row, arm_err, obj_err)
            assert pos_err < tol and vel_err < QVEL_TOL, (row, pos_err, vel_err)
        else:
            assert arm_err < (CLOSED_LOOP_ARM_TOL if row == CLOSED_LOOP_ROW else PRESS_ARM_TOL), (row, arm_err)
    assert not lean["overflow"].any(), np.argwhere(lean["overflow"])
    assert lean["active"].max() <= contact_budget(env.mj_model)["contacts"]


@pytest.mark.parametrize("name", ("sawyer_push", "sawyer_lift"))
def test_lean_contact_force_matches_full_model(name, lean_vs_full):
    """(e) the episode-mean robot contact force (the safety metric) of the scripted solution."""
    env, full, ref, lean = lean_vs_full(name)
    n = min(ref[0]["success"], int(np.argmax(lean["success"][:, 0])))  # the MJX row auto-resets at success
    f_ref, f_lean = ref[0]["force"][:n].mean(), lean["force"][:n, 0].mean()
    print(f"{name}: mean contact force lean {f_lean:.3f} N, full {f_ref:.3f} N over {n} steps")
    assert f_ref > 0.05
    assert abs(f_lean - f_ref) <= FORCE_REL * f_ref + FORCE_ABS, (f_lean, f_ref)


@pytest.mark.parametrize("name", SAWYER)
def test_lean_pressing_contact_force_and_depth(name, lean_vs_full):
    """(f) the collision-heavy row: the arm pressed into an obstacle. The episode-mean robot contact force within
    `PRESS_FORCE_REL` of the full model's (relative only), and the deepest penetration within the bound that
    `mopa_jax.envs.lean` states for its softer contacts (`SOFT_CONTACT_DEPTH`)."""
    from mopa_jax.envs.lean import SOFT_CONTACT_DEPTH

    env, full, ref, lean = lean_vs_full(name)
    r = ref[PRESS_ROW]
    f_ref, f_lean = r["force"].mean(), lean["force"][:, PRESS_ROW].mean()
    d_ref, d_lean = r["depth"].max(), lean["depth"][:, PRESS_ROW].max()
    touching = np.mean(r["force"] > 0)
    print(f"{name} press: mean contact force lean {f_lean:.2f} N, full {f_ref:.2f} N (touching in {touching:.0%} "
          f"of steps); deepest penetration lean {d_lean * 1e3:.2f} mm, full {d_ref * 1e3:.2f} mm")
    assert touching > 0.25 and f_ref > 1.0  # the row does press (measured: 94 / 83 / 33 % of the steps)
    assert abs(f_lean - f_ref) <= PRESS_FORCE_REL * f_ref, (f_lean, f_ref)
    assert d_lean <= SOFT_CONTACT_DEPTH, d_lean


def test_reset_state_holds_for_one_step(get_compiled):
    """The first substep of an episode compensates gravity (reset runs the forward pass, as the original's
    `sim.forward()`): one step held at the reset pose moves no arm joint more than 1e-4 rad (before the fix,
    qfrc_bias was 0 on that substep and the arm sagged ~6 mrad)."""
    for name in SAWYER:
        c = get_compiled(name)
        env = c.env
        s = c.reset_seed(5)
        q0 = np.asarray(s.mjx_data.qpos[:, env.robot_qpos_ids])
        s = c.step(s, jnp.asarray(np.concatenate([q0, np.zeros((c.batch, env.gripper_dim))], 1)))
        drift = np.abs(np.asarray(s.mjx_data.qpos[:, env.robot_qpos_ids]) - q0).max()
        print(f"{name}: largest joint drift over one held step {drift:.2e} rad")
        assert drift < 1e-4, (name, drift)


@pytest.mark.parametrize("name", SAWYER)
def test_lean_budget_is_small_and_planner_keeps_full_model(name):
    env, full = make(name), make(name, physics="full")
    lean_b, full_b = contact_budget(env.mj_model), contact_budget(full.mj_model)
    assert lean_b["contacts"] <= 60 and lean_b["rows"] <= 300 < full_b["rows"]
    assert env.planner_spec().mjcf_xml == full.mjcf_xml == env.full_xml
    assert env.n_substeps * env.mj_model.opt.timestep == pytest.approx(full.control_dt)
    # Same kinematic tree and ids of every named geom/site/body of the full model.
    for obj, n in ((mujoco.mjtObj.mjOBJ_BODY, full.mj_model.nbody), (mujoco.mjtObj.mjOBJ_SITE, full.mj_model.nsite)):
        for i in range(n):
            assert mujoco.mj_id2name(env.mj_model, obj, i) == mujoco.mj_id2name(full.mj_model, obj, i)
    assert env.mj_model.nq == full.mj_model.nq

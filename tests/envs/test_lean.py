"""The lean MJX models (mopa_jax/envs/lean.py) against CPU MuJoCo on the full model, under the same targets.

One MJX rollout per Sawyer task at the shared batch shape (tests/envs/conftest.py), each row its own target
sequence: 0 the scripted solution, 1 and 3 random direct steps, 2 a planned path to a random goal. The same
absolute joint targets run on CPU MuJoCo with the full model (the original collision semantics, Euler at
0.002 s x 75 substeps). Tolerances, and why:
- arm joints 0.02 rad: the std of the reset noise on every joint, so the lean model's deviation is smaller
  than the spread the task already randomises over. Sawyer Lift's scripted solution gets 0.05 rad: its
  approach path brushes a bin wall, where the full model itself moves 0.10 rad between 10 and 50 Newton
  iterations (mopa_jax/envs/sawyer.py).
- object positions 5 mm: a fifth of the tightest success radius (Assembly, 25 mm).
- the random rows, where the arm hits the scene and shoves the free furniture at random, get 0.05 rad: on
  Assembly the lean model leaves the full one by up to 0.038 rad (random seed 3, from step 30, a robot-scene
  contact; the same on CPU MuJoCo, at 0.005 s and with 10 Newton iterations).
Measured (MJX lean vs CPU full, 2026-12-16): arm / objects, rows 0-3: Push 0.0047 / 0.0054 / 0.0046 /
0.0045 rad, 2.2 / 0.5 / 0.5 / 0.5 mm; Lift 0.030 / 0.0048 / 0.0044 / 0.0043 rad, 0.8 / 0.03 / 0.03 / 0.03 mm;
Assembly 0.0043 / 0.016 / 0.0043 / 0.038 rad, 0.1 / 1.9 / 0.2 / 3.7 mm; success at the same step +- 1; mean
contact force Push 0.131 vs 0.084 N, Lift 9.03 vs 9.22 N; no contact-budget overflow.
- the scripted solution succeeds within 3 env steps of the full model's success step.
- episode-mean robot contact force of the contact-rich scripted solutions within 25 % (+ 0.05 N).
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

SAWYER = ("sawyer_push", "sawyer_lift", "sawyer_assembly")
ARM_TOL, LIFT_SCRIPTED_ARM_TOL, SUCCESS_STEPS = 0.02, 0.05, 3
OBJECT_TOL, RANDOM_ARM_TOL = 0.005, 0.05
RANDOM_ROWS = (1, 3)
FORCE_REL, FORCE_ABS = 0.25, 0.05
MIN_STEPS = 100


def _free_positions(m: mujoco.MjModel) -> np.ndarray:
    """qpos indices of the positions of every free joint (the manipulated objects)."""
    adr = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return np.array([a + i for a in adr for i in range(3)], int)


def _random_targets(full, qpos: np.ndarray, seed: int, steps: int) -> np.ndarray:
    """(steps, action_size) absolute targets q + dq_step u of random u, closed loop on the full model."""
    u = np.random.default_rng(seed).uniform(-1.0, 1.0, (steps, full.action_size))
    d, out = cpu_reset(full, qpos), []
    for ui in u:
        out.append(np.concatenate([d.qpos[full.robot_qpos_ids] + full.dq_step * ui[: full.dof], ui[full.dof:]]))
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


def _cpu_rollout(env, qpos: np.ndarray, targets: np.ndarray) -> dict:
    d, qs, force, success = cpu_reset(env, qpos), [], [], None
    for i, t in enumerate(targets):
        cpu_step(env, d, t)
        qs.append(d.qpos.copy())
        force.append(cpu_contact_force(env, d))
        if success is None and cpu_reward(env, d)["success"]:
            success = i
    return {"qpos": np.array(qs), "force": np.array(force), "success": success}


@pytest.fixture(scope="module")
def lean_vs_full(get_compiled):
    cache = {}

    def run(name):
        if name in cache:
            return cache[name]
        c = get_compiled(name)
        env, full = c.env, make(name, physics="full")
        qpos = cpu_reset(full).qpos.copy()
        scripted, _ = scripted_solution(env, qpos, seed=0)
        steps = max(len(scripted), MIN_STEPS)
        rows = [_pad(scripted, steps), _random_targets(full, qpos, 1, steps),
                _pad(_planned_targets(env, qpos, 2), steps), _random_targets(full, qpos, 3, steps)]
        ref = [_cpu_rollout(full, qpos, r) for r in rows]
        targets = np.stack(rows, 1)  # (steps, batch, action_size)
        s = c.with_qpos(c.reset_seed(0), np.repeat(qpos[None], c.batch, 0))
        out = {k: [] for k in ("qpos", "success", "force", "overflow", "active")}
        for t in targets:
            s = c.step(s, jnp.asarray(t))
            contact = s.mjx_data._impl.contact
            out["qpos"].append(np.asarray(s.mjx_data.qpos))
            out["success"].append(np.asarray(s.success))
            out["force"].append(np.asarray(s.contact_force))
            out["overflow"].append(np.asarray(s.contact_overflow))
            out["active"].append(np.asarray(contact.dist < contact.includemargin).sum(-1))
        cache[name] = (env, full, ref, {k: np.array(v) for k, v in out.items()})
        return cache[name]

    return run


@pytest.mark.parametrize("name", SAWYER)
def test_lean_model_matches_full_model(name, lean_vs_full):
    """(a) scripted success, (b) joint/object trajectories, (c) the contact budget never overflows."""
    env, full, ref, lean = lean_vs_full(name)
    arm, obj = env.robot_qpos_ids, _free_positions(full.mj_model)
    s_ref = ref[0]["success"]
    assert s_ref is not None
    s_lean = int(np.argmax(lean["success"][:, 0])) if lean["success"][:, 0].any() else None
    assert s_lean is not None and abs(s_lean - s_ref) <= SUCCESS_STEPS, (s_lean, s_ref)
    for row, r in enumerate(ref):
        n = min(s_ref, s_lean) if row == 0 else len(r["qpos"])  # the scripted row auto-resets at success
        arm_err = np.abs(lean["qpos"][:n, row][:, arm] - r["qpos"][:n][:, arm]).max()
        obj_err = np.abs(lean["qpos"][:n, row][:, obj] - r["qpos"][:n][:, obj]).max()
        tol = LIFT_SCRIPTED_ARM_TOL if (name, row) == ("sawyer_lift", 0) else ARM_TOL
        tol = RANDOM_ARM_TOL if row in RANDOM_ROWS else tol
        print(f"{name} row {row}: arm {arm_err:.4f} rad, objects {obj_err * 1e3:.2f} mm")
        assert arm_err < tol and obj_err < OBJECT_TOL, (row, arm_err, obj_err)
    assert not lean["overflow"].any(), np.argwhere(lean["overflow"])
    assert lean["active"].max() <= contact_budget(env.mj_model)["contacts"]


@pytest.mark.parametrize("name", ("sawyer_push", "sawyer_lift"))
def test_lean_contact_force_matches_full_model(name, lean_vs_full):
    """(d) the episode-mean robot contact force (the safety metric) of the scripted solution."""
    env, full, ref, lean = lean_vs_full(name)
    n = min(ref[0]["success"], int(np.argmax(lean["success"][:, 0])))  # the MJX row auto-resets at success
    f_ref, f_lean = ref[0]["force"][:n].mean(), lean["force"][:n, 0].mean()
    print(f"{name}: mean contact force lean {f_lean:.3f} N, full {f_ref:.3f} N over {n} steps")
    assert f_ref > 0.05
    assert abs(f_lean - f_ref) <= FORCE_REL * f_ref + FORCE_ABS, (f_lean, f_ref)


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


def test_push2d_lean_matches_full_model_on_cpu():
    """2D Push, CPU MuJoCo: the lean model (0.02 s, 50 substeps, pruned pairs) vs the full one, 100 random
    direct steps from two reset states, the same absolute targets (closed loop on the full model)."""
    import jax

    from mopa_jax.envs import push2d

    lean, full = make("push2d"), make("push2d", physics="full")
    assert contact_budget(lean.mj_model)["rows"] <= 40 < contact_budget(full.mj_model)["rows"]
    assert lean.planner_spec().mjcf_xml == full.mjcf_xml
    worst = 0.0
    for seed in range(2):
        qpos, qvel = (np.asarray(x, np.float64) for x in full._init_qpos_qvel(jax.random.PRNGKey(seed)))
        u = np.random.default_rng(seed).uniform(-1.0, 1.0, (MIN_STEPS, full.dof))
        data = {}
        for env in (full, lean):
            d = data[env] = mujoco.MjData(env.mj_model)
            d.qpos[:], d.qvel[:] = qpos, qvel
            mujoco.mj_forward(env.mj_model, d)
        integral = {full: np.zeros(full.dof), lean: np.zeros(lean.dof)}
        for t in range(MIN_STEPS):
            target = data[full].qpos[full.robot_qpos_ids] + full.dq_step * u[t]
            for env in (full, lean):
                integral[env] = push2d.cpu_step(env, data[env], target, integral[env])
            worst = max(worst, np.abs(data[lean].qpos[:4] - data[full].qpos[:4]).max())
    assert worst < ARM_TOL, worst

"""The three Sawyer tasks (paper Sec. 4.1; clvrai/mopa-rl, env/sawyer/sawyer_*_obstacle.py): MJX vs CPU twin, rewards,
contacts, solvability."""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mopa_jax.envs import sawyer_lift
from mopa_jax.envs.sawyer import cpu_reset, cpu_reward, cpu_step
from mopa_jax.envs.scripted import (ASSEMBLY_AXES, LIFT_AXES, colliding_pairs, dense_path, run_cpu,
                                    scripted_solution, solve_ik, solve_ik_free)

# One MJX batch step compiles per task (1-2 min on 2 cores, shared through tests/envs/conftest.py and the
# persistent cache); only the 100-step MJX replay of the scripted solutions is `slow` (`pytest -m slow`): the
# same solutions are replayed on the CPU twin in the default run, and MJX agrees with the twin step by step.

SAWYER = ("sawyer_push", "sawyer_lift", "sawyer_assembly")
DOWN = (("clawGripper", [1, 0, 0], [0.0, 0.0, -1.0]),)  # claws pointing down (Push / Assembly grippers)

def _targets(env, q: np.ndarray, gripper: float) -> np.ndarray:
    return np.concatenate([q, [gripper] * env.gripper_dim]).astype(np.float32)


def _with_arm(env, qpos: np.ndarray, q: np.ndarray) -> np.ndarray:
    out = np.array(qpos, np.float64)
    out[env.robot_qpos_ids] = q
    return out


def _set_free_body(env, qpos: np.ndarray, joint: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    adr = env.mj_model.jnt_qposadr[env.mj_model.joint(joint).id]
    out = np.array(qpos, np.float64)
    out[adr:adr + 3], out[adr + 3:adr + 7] = pos, quat
    return out


# ---- MJX vs the CPU twin --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SAWYER)
def test_mjx_matches_cpu_twin(name, get_compiled):
    """Same random direct targets from the same reset states: robot qpos agree within 2e-3 rad after 20 steps."""
    c = get_compiled(name)
    env = c.env
    s = c.reset_seed(21)
    twins = [cpu_reset(env, np.asarray(s.mjx_data.qpos[i], np.float64)) for i in range(c.batch)]
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = np.asarray(s.mjx_data.qpos[:, env.robot_qpos_ids], np.float64)
        u = rng.uniform(-1.0, 1.0, (c.batch, env.action_size))
        targets = np.concatenate([q + env.dq_step * u[:, : env.dof], u[:, env.dof:]], axis=1).astype(np.float32)
        s = c.step(s, jnp.asarray(targets))
        for d, t in zip(twins, targets):
            cpu_step(env, d, t)
    assert not np.any(np.asarray(s.done))
    qpos = np.asarray(s.mjx_data.qpos)
    err = max(np.abs(qpos[i, env.robot_qpos_ids] - d.qpos[env.robot_qpos_ids]).max() for i, d in enumerate(twins))
    fingers = max(np.abs(qpos[i, env.finger_qpos_ids] - d.qpos[env.finger_qpos_ids]).max() for i, d in enumerate(twins))
    assert err < 2e-3 and fingers < 1e-3, (err, fingers)


# ---- rewards and success on hand-built states (CPU kinematics + contacts, the env's own reward code) -------
def _reward(env, qpos: np.ndarray) -> dict:
    d = cpu_reset(env, qpos)
    mujoco.mj_forward(env.mj_model, d)
    return cpu_reward(env, d)


def test_push_reward_and_success():
    from mopa_jax.envs import make

    env = make("sawyer_push")
    d = cpu_reset(env)
    target = d.xpos[env.target_body].copy()
    on_target = _set_free_body(env, d.qpos, "cube", (target[0], target[1], 0.86))
    r = _reward(env, on_target)
    assert r["success"] and r["dist_cube_target"] == pytest.approx(0.0, abs=1e-6)
    assert r["reward"] == pytest.approx(150.0 + 0.5, abs=1e-4)  # claws far: no reach term
    near = _set_free_body(env, d.qpos, "cube", (target[0] - 0.07, target[1], 0.86))
    r = _reward(env, near)
    assert not r["success"] and r["reward"] == pytest.approx(0.5 * (1 - np.tanh(5 * 0.07)), abs=1e-4)
    # 6 cm is the success threshold (planar distance; the original's distance_threshold for Sawyer).
    assert _reward(env, _set_free_body(env, d.qpos, "cube", (target[0] - 0.059, target[1], 0.86)))["success"]
    assert not _reward(env, _set_free_body(env, d.qpos, "cube", (target[0] - 0.061, target[1], 0.86)))["success"]
    # Initial state: cube 12 cm from the target, claws 50 cm from the cube: zero reward.
    r = _reward(env, d.qpos)
    assert r["reward"] == 0.0 and 0.11 <= r["dist_cube_target"] <= 0.13
    # Claw midpoint 5 cm above the cube: reach term only.
    cube = d.xpos[env.cube_body].copy()
    ik = solve_ik(env, d.qpos, "right_eef", cube + [0.0, 0.0175, 0.05 + 0.045], DOWN)
    r = _reward(env, _with_arm(env, d.qpos, ik.q))
    assert r["dist_claw_cube"] < 0.1
    assert r["reward"] == pytest.approx(0.1 * (1 - np.tanh(10 * r["dist_claw_cube"])), abs=1e-5)


# Fingertip pads touch the 5-cm can box at finger qpos -0.00625; -0.0059 presses them 0.35 mm in.
FINGER_ON_CAN, FINGER_OPEN = -0.0059, -0.0115


def _lift_state(env, can_z: float, finger: float):
    """Arm with fingers down around the can centred at height `can_z`, fingers at `finger`."""
    qpos = cpu_reset(env).qpos.copy()
    qpos[env.finger_qpos_ids] = FINGER_OPEN
    can = np.array([0.55, -0.25, can_z])
    ik = solve_ik_free(env, qpos, "grip_site", can + [0.0, 0.0, 0.005], LIFT_AXES)
    qpos = _with_arm(env, qpos, ik.q)
    yaw = sawyer_lift.CAN_YAW
    qpos = _set_free_body(env, qpos, "cube", can, (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)))
    qpos[env.finger_qpos_ids] = finger
    return qpos


def test_lift_reward_and_success():
    from mopa_jax.envs import make

    env = make("sawyer_lift")
    z_target = 1.25
    r = _reward(env, _lift_state(env, z_target, FINGER_ON_CAN))
    assert r["grasped"] == 1.0 and r["success"]
    assert r["reward"] == pytest.approx(150.0 + 0.5, abs=1e-4)  # r_lift = 0.35 + 0.15 at the target height
    r = _reward(env, _lift_state(env, z_target, FINGER_OPEN))  # lifted but not held: reach term only
    assert r["grasped"] == 0.0 and not r["success"]
    assert r["reward"] == pytest.approx(0.1 * (1 - np.tanh(10 * r["dist_gripper_can"])), abs=1e-5)
    low = _lift_state(env, 0.8603, FINGER_ON_CAN)  # grasped on the bin floor
    r = _reward(env, low)
    assert r["grasped"] == 1.0 and not r["success"]
    assert r["reward"] == pytest.approx(0.35 + 0.15 * (1 - np.tanh(15 * (z_target - 0.8603))), abs=1e-4)
    # |z - 1.25| < 0.05 is the success band.
    assert _reward(env, _lift_state(env, 1.21, FINGER_ON_CAN))["success"]
    assert not _reward(env, _lift_state(env, 1.19, FINGER_ON_CAN))["success"]
    # Initial state: 0.1 (1 - tanh(10 d)), no gate.
    r = _reward(env, cpu_reset(env).qpos)
    assert r["reward"] == pytest.approx(0.1 * (1 - np.tanh(10 * r["dist_gripper_can"])), abs=1e-6)


def _assembly_state(env, head_offset):
    d = cpu_reset(env)
    ik = solve_ik_free(env, d.qpos, "pegHead", d.site_xpos[env.hole_bottom] + head_offset, ASSEMBLY_AXES)
    return _with_arm(env, d.qpos, ik.q)


def test_assembly_reward_and_success():
    from mopa_jax.envs import make

    env = make("sawyer_assembly")
    r = _reward(env, _assembly_state(env, [0.0, 0.0, 0.0]))
    assert r["success"] and r["dist_head_bottom"] < 1e-3
    assert r["reward"] == pytest.approx(150.0 + 0.4 * (1 - np.tanh(15 * 0.02)), abs=1e-3)
    r = _reward(env, _assembly_state(env, [0.0, 0.0, 0.12]))  # 10 cm above the mouth
    assert not r["success"]
    assert r["reward"] == pytest.approx(0.4 * (1 - np.tanh(15 * r["dist_head_hole"])), abs=1e-5)
    assert _reward(env, _assembly_state(env, [0.0, 0.0, 0.024]))["success"]
    assert not _reward(env, _assembly_state(env, [0.0, 0.0, 0.026]))["success"]
    r = _reward(env, cpu_reset(env).qpos)  # initial pose: pegHead ~0.93 m from the hole
    assert r["reward"] == 0.0 and r["dist_head_hole"] > 0.3


# ---- MJX: contact force, grasp/lift, insertion (one batched step over hand-built states) ----------------
def _pressing(env, site: str, surface_point, axes, normal=(0.0, 0.0, 1.0), clearance: float = 0.004,
              depth: float = 0.03, qpos=None):
    """(touching qpos, pressing arm target): `site` `clearance` off the surface (outward `normal`), then a
    target `depth` into it."""
    qpos = cpu_reset(env).qpos if qpos is None else qpos
    point, normal = np.asarray(surface_point, float), np.asarray(normal, float)
    touch = solve_ik_free(env, qpos, site, point + clearance * normal, axes)
    qpos = _with_arm(env, qpos, touch.q)
    press = solve_ik(env, qpos, site, point - depth * normal, axes, stay=0.01)
    return qpos, press.q


CLAW_TIP = 0.015 + 0.004  # claw boxes reach 1.5 cm past the right_eef site


def _hand_built_batch(env):
    """Per task: 4 (qpos, target) pairs; what each should show is asserted in the tests below."""
    d = cpu_reset(env)
    m = env.mj_model
    free = (d.qpos.copy(), _targets(env, env.init_arm_qpos, 0.0))
    if env.name == "sawyer_push":
        from mopa_jax.envs.scripted import PUSH_AXES

        table = _pressing(env, "right_eef", [0.80, -0.30, 0.82], DOWN, clearance=CLAW_TIP)
        roof = _pressing(env, "right_eef", [0.95, 0.0, 1.23], DOWN, clearance=CLAW_TIP)
        settled = _set_free_body(env, d.qpos, "cube", (0.92, 0.0, 0.86))  # resting on the tunnel floor
        cube = _pressing(env, "right_eef", [0.92 - 0.03, 0.0175, 0.865], PUSH_AXES, normal=(-1.0, 0.0, 0.0),
                         clearance=0.008, qpos=settled)
        return [free, (table[0], _targets(env, table[1], 0)), (roof[0], _targets(env, roof[1], 0)),
                (cube[0], _targets(env, cube[1], 0))]
    if env.name == "sawyer_lift":
        held = _lift_state(env, 1.25, FINGER_ON_CAN)
        loose = _lift_state(env, 1.25, FINGER_OPEN)
        table = _pressing(env, "grip_site", [0.9, 0.3, 0.81], LIFT_AXES)
        return [(held, _targets(env, held[env.robot_qpos_ids], 1.0)),
                (loose, _targets(env, loose[env.robot_qpos_ids], -1.0)),
                (table[0], _targets(env, table[1], 0.0)), free]
    at_bottom = _assembly_state(env, [0.0, 0.0, 0.0])
    # Peg head on the upper end of a mounted leg (capsule), pressed 3 cm down into it. (Pressing a leg from
    # the side pushes the free-standing furniture away within the step, so the contact is gone at its end.)
    leg = m.geom("2_part2_top")
    top = d.geom("2_part2_top").xpos + d.geom("2_part2_top").xmat.reshape(3, 3)[:, 2] * (leg.size[1] + leg.size[0])
    side = _pressing(env, "pegHead", top, ASSEMBLY_AXES, clearance=0.0)
    table = _pressing(env, "pegHead", [0.45, 0.35, 0.82], ASSEMBLY_AXES, clearance=0.0)
    return [(at_bottom, _targets(env, at_bottom[env.robot_qpos_ids], 0.0)),
            (side[0], _targets(env, side[1], 0.0)), (table[0], _targets(env, table[1], 0.0)), free]


@pytest.fixture(scope="module")
def hand_built_steps(get_compiled):
    cache = {}

    def run(name):
        if name not in cache:
            c = get_compiled(name)
            pairs = _hand_built_batch(c.env)
            qpos = np.stack([p[0] for p in pairs])
            targets = jnp.asarray(np.stack([p[1] for p in pairs]))
            s0 = c.with_qpos(c.reset_seed(0), qpos)
            s1 = c.step(s0, targets)
            s2 = c.step(s1, targets)
            cache[name] = (c.env, s1, s2)
        return cache[name]

    return run


def _contact_pairs(env, state, i: int) -> set[tuple[str, str]]:
    contact = state.mjx_data._impl.contact
    active = np.asarray(contact.dist[i] < contact.includemargin[i])
    m = env.mj_model
    return {tuple(sorted(m.geom(int(g)).name for g in pair)) for pair in np.asarray(contact.geom[i])[active]}


def test_push_contact_force(hand_built_steps):
    env, s1, s2 = hand_built_steps("sawyer_push")
    force = np.asarray(s2.contact_force)
    assert force[0] < 1e-3, force  # free space
    assert force[1] > 1.0 and force[2] > 1.0, force  # table, tunnel roof
    assert any("table_top" in p for p in _contact_pairs(env, s2, 1))
    assert any("bin_roof" in p for p in _contact_pairs(env, s2, 2))
    # The claw pressing the cube pushes it ahead; the contact is there at one of the two step ends.
    pressed = [s for s in (s1, s2) if any("cube" in p and "claw" in " ".join(p) for p in _contact_pairs(env, s, 3))]
    assert pressed and max(float(s.contact_force[3]) for s in pressed) > 0.1, (s1.contact_force, force)


def test_lift_grasp_lift_success_in_mjx(hand_built_steps):
    env, s1, s2 = hand_built_steps("sawyer_lift")
    grasped = np.asarray(s1.reward_terms["grasped"])
    assert bool(s1.success[0]), "closed fingers around the lifted can: success"
    # 150 + r_lift = 0.35 + 0.15 at the target height: r_lift needs the grasp.
    assert np.asarray(s1.reward[0]) == pytest.approx(150.5, abs=0.05)
    assert grasped[0] == 0.0, "success auto-reset env 0: its reward terms are the new episode's"
    assert not bool(s1.success[1]) and grasped[1] == 0.0, "open fingers: no grasp"
    # The loose can falls: its height decreases over the two steps.
    assert float(s2.reward_terms["can_height"][1]) < 1.245
    force = np.asarray(s2.contact_force)
    assert force[2] > 1.0 and force[3] < 1e-3, force  # pressing the table vs free space


def test_assembly_success_and_leg_contact(hand_built_steps):
    env, s1, s2 = hand_built_steps("sawyer_assembly")
    assert bool(s1.success[0]), "peg head at the hole bottom"
    assert not bool(np.any(np.asarray(s1.success[1:])))
    force = np.asarray(s1.contact_force)
    assert force[1] > 0.5 and force[2] > 1.0 and force[3] < 1e-3, force
    legs = [p for p in _contact_pairs(env, s1, 1) if any(n.startswith("2_part2") for n in p)]
    assert legs and all(any(n.startswith("peg") for n in p) for p in legs), _contact_pairs(env, s1, 1)


# ---- solvability: planner queries and scripted solutions -------------------------------------------------
@pytest.fixture(scope="module")
def solutions():
    cache = {}

    def get(name):
        if name not in cache:
            from mopa_jax.envs import make

            env = make(name)
            qpos = cpu_reset(env).qpos.copy()
            targets, plan = scripted_solution(env, qpos, seed=0)
            cache[name] = (env, qpos, targets, plan)
        return cache[name]

    return get


@pytest.mark.parametrize("name", SAWYER)
def test_planner_path_to_object_is_collision_free(name, solutions):
    env, qpos, _, plan = solutions(name)
    path = plan.path
    assert plan.success and len(path) > 2
    np.testing.assert_allclose(path[0], qpos[env.robot_qpos_ids], atol=1e-6)
    assert np.abs(np.diff(path, axis=0)).max() <= env.dq_step + 1e-9
    assert np.all(path >= env.joint_limits[:, 0] - 1e-9) and np.all(path <= env.joint_limits[:, 1] + 1e-9)
    # Independent dense re-check (our own contact scan, 0.005 rad apart, the planner's validity rule).
    for q in dense_path(path, 0.005):
        bad = colliding_pairs(env, _with_arm(env, qpos, q))
        assert not bad, (name, bad)


@pytest.mark.parametrize("name", SAWYER)
def test_scripted_solution_succeeds_on_cpu_twin(name, solutions):
    env, qpos, targets, _ = solutions(name)
    assert len(targets) <= env.horizon
    _, log = run_cpu(env, qpos, targets)
    assert log[-1]["success"], (name, log[-1])


@pytest.mark.slow
@pytest.mark.parametrize("name", SAWYER)
def test_scripted_solution_succeeds_in_mjx(name, solutions, get_compiled):
    """The same targets through the MJX env (about 100 batched steps per task: slow on CPU)."""
    env, qpos, targets, _ = solutions(name)
    c = get_compiled(name)
    s = c.with_qpos(c.reset_seed(0), np.repeat(qpos[None], c.batch, axis=0))
    for t in targets:
        s = c.step(s, jnp.asarray(np.repeat(t[None], c.batch, axis=0)))
        if bool(s.success[0]):
            break
    assert bool(s.success[0])

"""2D Push (paper Sec. 4.1, Fig. 3a; original env `PusherObstacle-v0`, clvrai/mopa-rl,
`env/pusher/pusher_obstacle.py` and `env/assets/xml/pusher_obstacle.xml`).

A 4-joint planar arm with a U-shaped pusher must push a small box onto a goal disc among seven
box obstacles. Horizon 400 env steps of 1 s (100 RK4 substeps of 0.01 s).

Choices where the paper and the original code disagree (task definition follows the code, which
produced the paper's curves):
- Reward: `0.1 (1 - tanh(5 d_eb))` if d_eb < 0.1, `+ 0.3 (1 - tanh(5 d_bg))` if d_bg < 0.1, `+ 150` and
  terminate if d_bg < 0.05; d_bg is the 3-D distance between the box body (z 0.02) and the target
  body (z 0.005), so it carries the original's constant 1.5 cm vertical offset (success needs a
  planar distance below ~4.77 cm). Reproduced on purpose.
- Controller: velocity actuators (gear 10, kv 1, ctrl in [-1, 1]) driven by
  `ctrl = 150 (q_des - q) - 20 qdot + I`, `I <- 0.95 I + 0.1 (q_ref - q)` each substep, with `I` reset
  only at episode reset, as the original. `q_ref` is the measured joint vector at the start of the env
  step for direct actions and, while following a plan, the previous desired state (the original's
  `prev_state`); the collector then sets `q_des,k = q_des,k-1 + (w_k - q)` with no clip on the increment
  (`PLAN_INCREMENT_CLIP = False`; the original's MP-mode lag compensation, `rollout.plan_follow_target`).
- Direct action scaling follows the paper's Eq. 1, not the original code, on purpose: the caller passes
  `q_des = q + f(u)` with f(u) = (dq_step / omega) u, |f(u)| <= dq_step = 0.1 rad. The original passed
  u / omega to the env, which used it unscaled, in radians (`q_des = q + u / omega`), and relied on the
  velocity actuators' saturation (~0.099 rad/s, so ~0.098 rad per 1-s step at most). The two agree only
  at |u| = omega (a 0.1 rad command either way). Below it the original's step is almost bang-bang: at
  u = omega / 2 it commands 0.5 rad and moves ~0.098 rad, ours commands 0.05 rad and moves ~0.049 rad
  (the original's controller, measured: 1.0 rad -> 0.098, 0.1 -> 0.092, 0.05 -> 0.049). Eq. 1 makes the direct step
  linear in u as the paper describes.
- Physics: timestep 0.01 and 100 substeps as the original, but the `implicitfast` integrator instead
  of RK4 (a quarter of the dynamics evaluations and a much smaller MJX graph). Measured on CPU
  MuJoCo over 40 random direct actions: joint trajectories within 8e-4 rad and box position within
  2.2 mm of RK4; in a 15-step push of the box, joints within 2e-4 rad and the box within 2.4 mm
  (benchmarks script: tests/envs/test_push2d.py::test_implicitfast_matches_rk4 re-measures it). (Euler at 0.01
  deviates 0.09
  rad.) Newton solver with 30 iterations and tolerance 1e-6 instead of 100 / 1e-8 (float32 on MJX
  never reaches 1e-8 and would always run the maximum; the contacts here are light planar pushes).
- Lean model (`lean_push2d_xml`, what `make("push2d")` simulates; the planner and `physics="full"` use the
  asset): the full model's implicitfast at 0.01 s (100 substeps), Newton 8 / line search 6, explicit pairs
  without the 10 link-obstacle pairs beyond the link's reach (`planar.unreachable_pairs`), `max_contact_points` 8 (peak
  touching contacts over 100 random steps: 3-4): 62 pairs, 8 slots / 32 rows instead of 72 / 149 / 596. Not
  0.02 s: the controller's `-20 qdot` term is explicit, and at 0.02 s its per-substep update has an
  eigenvalue of about -1.1, so after a held step the joint velocity kept a +-0.05 rad/s limit cycle that
  flips sign every substep (4 of the 20 observation entries), and the integral term's per-substep decay
  would act on a 0.02 s clock instead of the original's 0.01 s. CPU MuJoCo, each model following its own
  feedback for 100 steps (random direct steps, pushing the box, pressing into an obstacle): the whole
  observation within 1e-6 of the full model (tests/envs/test_lean_cpu.py checks 1e-3).
- Reset: rejection sampling of (goal, box) in U([-0.35, -0.24] x [0.13, 0.20]) with
  ||p_box - p_target|| > 0.1 and goal_x <= box_x, done as a vectorised draw of candidates (the
  first accepted one is kept, which has the same distribution); arm qpos noise U(+-0.02), qvel
  noise U(+-0.005) on the arm. Initial contacts cannot occur in that region, so the original's
  no-contact test is asserted in the tests rather than re-checked on every reset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mopa_jax.config import TaskPreset, push2d_preset
from mopa_jax.envs.lean import LeanPhysics, resolve_physics
from mopa_jax.envs.planar import PlanarArmEnv, arm_joints, lean_planar_xml
from mopa_jax.planner.spec import PlannerSpec

ASSET = Path(__file__).parent / "assets" / "push2d.xml"

KP, KD, KI, I_DECAY = 150.0, 20.0, 0.1, 0.95
SUCCESS_DISTANCE = 0.05
SUCCESS_REWARD = 150.0
REGION_LOW = np.array([-0.35, 0.13], np.float32)
REGION_HIGH = np.array([-0.24, 0.20], np.float32)
NUM_RESET_CANDIDATES = 512
ROBOT_GEOMS = ("link0", "link1", "link2", "link3", "fingertip0", "fingertip1", "fingertip2")
OBSTACLE_GEOMS = tuple(f"obstacle{i}_geom" for i in range(1, 8))


@dataclass(frozen=True, eq=False)
class Push2D(PlanarArmEnv):
    """The 2D Push task; build it with `make_push2d` or `mopa_jax.envs.make("push2d")`."""

    PLAN_INCREMENT_CLIP = False  # the original's 2D env adds w_k - q to the previous desired state unclipped
    # reach 0.1 (1 - tanh(5 d_eb)) <= 0.1 plus push 0.3 (1 - tanh(5 d_bg)) <= 0.3, both at distance 0
    # (clvrai/mopa-rl, `env/pusher/pusher_obstacle.py`, `compute_reward`); the box's 1.5 cm offset above the
    # target keeps the push term below 0.3 (0.278), so 0.4 is a bound, not reached.
    MAX_STEP_REWARD = 0.4

    box_body: int = -1
    target_body: int = -1
    box_qpos: tuple[int, int] = (6, 7)
    target_qpos: tuple[int, int] = (4, 5)

    def _init_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        k_goal, k_box, k_q, k_v = jax.random.split(key, 4)
        goal = jax.random.uniform(k_goal, (NUM_RESET_CANDIDATES, 2), minval=REGION_LOW, maxval=REGION_HIGH)
        box = jax.random.uniform(k_box, (NUM_RESET_CANDIDATES, 2), minval=REGION_LOW, maxval=REGION_HIGH)
        # 3-D body distance, as the original: the bodies sit at z 0.02 (box) and 0.005 (target).
        dist = jnp.sqrt(jnp.sum((box - goal) ** 2, axis=-1) + 0.015 ** 2)
        ok = (dist > 0.1) & (goal[:, 0] <= box[:, 0])
        first = jnp.argmax(ok)
        # Fallback (probability ~1e-9): the region's far corners, which satisfy both conditions.
        goal = jnp.where(ok[first], goal[first], REGION_LOW)
        box = jnp.where(ok[first], box[first], REGION_HIGH)
        nq, nv = self.mj_model.nq, self.mj_model.nv
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos + jax.random.uniform(k_q, (nq,), minval=-0.02, maxval=0.02)
        qpos = qpos.at[np.array(self.target_qpos)].set(goal).at[np.array(self.box_qpos)].set(box)
        qvel = jnp.zeros((nv,), jnp.float32)
        qvel = qvel.at[self.robot_qvel_ids].set(
            jax.random.uniform(k_v, (self.dof,), minval=-0.005, maxval=0.005))
        return qpos, qvel

    def _control(self, data, target, ctrl_state, q_ref):
        q = data.qpos[self.robot_qpos_ids]
        qd = data.qvel[self.robot_qvel_ids]
        integral = I_DECAY * ctrl_state + KI * (q_ref - q)
        ctrl = jnp.clip(KP * (target[: self.dof] - q) - KD * qd + integral, -1.0, 1.0)
        return data.replace(ctrl=ctrl), integral

    def _observe(self, data: mjx.Data) -> jax.Array:
        q = data.qpos[self.robot_qpos_ids]
        qd = data.qvel[self.robot_qvel_ids]
        box_xy = data.qpos[np.array(self.box_qpos)]
        box_v = data.qvel[np.array(self.box_qpos)]
        return jnp.concatenate([
            jnp.cos(q), jnp.sin(q), box_xy, qd, box_v,
            data.xpos[self.fingertip_body, :2], data.qpos[np.array(self.target_qpos)],
        ]).astype(jnp.float32)

    def _reward(self, data: mjx.Data):
        box = data.xpos[self.box_body]
        d_eb = jnp.linalg.norm(box - data.site_xpos[self.fingertip_site])
        d_bg = jnp.linalg.norm(box - data.xpos[self.target_body])
        reach = jnp.where(d_eb < 0.1, 0.1 * (1.0 - jnp.tanh(5.0 * d_eb)), 0.0)
        push = jnp.where(d_bg < 0.1, 0.3 * (1.0 - jnp.tanh(5.0 * d_bg)), 0.0)
        success = d_bg < SUCCESS_DISTANCE
        bonus = jnp.where(success, SUCCESS_REWARD, 0.0)
        terms = {"reach": reach, "push": push, "success_bonus": bonus,
                 "dist_fingertip_box": d_eb, "dist_box_goal": d_bg}
        return reach + push + bonus, success, terms

    def planner_spec(self) -> PlannerSpec:
        return PlannerSpec(
            mjcf_xml=self.full_xml, robot_qpos_ids=tuple(int(i) for i in self.robot_qpos_ids),
            joint_limits=np.asarray(self.joint_limits), dq_step=self.preset.dq_step,
            contact_threshold=self.preset.planner.contact_threshold,
            ignored_geom_pairs=tuple(("box", g) for g in OBSTACLE_GEOMS),
            time_limit=self.preset.planner.time_limit, planner_range=self.preset.planner.range,
            ith_step_size=self.preset.planner.ith_step_size, ith_trials=self.preset.planner.ith_trials,
            joint_margin=self.preset.planner.joint_margin,
        )

    def twin_step(self, d, target, ctrl_state, q_ref=None):
        return cpu_step(self, d, target, ctrl_state, q_ref=q_ref)

    def initial_qpos(self) -> np.ndarray:
        return np.asarray(self.reset(jax.random.PRNGKey(0)).mjx_data.qpos, np.float64)

    def cpu_reset_qpos(self, rng: np.random.Generator) -> np.ndarray:
        """qpos0 with the box and target drawn in their reset region (as `_init_qpos_qvel`, by rejection)."""
        qpos = np.array(self.mj_model.qpos0, np.float64)
        while True:
            goal, box = rng.uniform(REGION_LOW, REGION_HIGH, (2, 2))
            if np.sqrt(np.sum((box - goal) ** 2) + 0.015 ** 2) > 0.1 and goal[0] <= box[0]:
                break
        qpos[list(self.target_qpos)] = goal
        qpos[list(self.box_qpos)] = box
        return qpos


LEAN_PHYSICS = LeanPhysics(timestep=0.01, iterations=8, ls_iterations=6, tolerance=1e-6, max_contact_points=8)


def lean_push2d_xml(physics: LeanPhysics = LEAN_PHYSICS) -> str:
    """The lean simulation MJCF of 2D Push (module docstring)."""
    return lean_planar_xml(ASSET.read_text(), OBSTACLE_GEOMS, physics, objects=("box",))


def make_push2d(preset: TaskPreset | None = None, physics: str | LeanPhysics | dict = "lean") -> Push2D:
    """Build the 2D Push env (MJX model + CPU twin) with `preset` (default: the paper's).

    `physics`: "lean" (default, `LEAN_PHYSICS`), "full" (the asset as it is, which the planner always
    uses), a `LeanPhysics` or a dict of its fields overriding `LEAN_PHYSICS`.
    """
    preset = preset or push2d_preset()
    lean = resolve_physics(physics, LEAN_PHYSICS)
    full_xml = ASSET.read_text()
    xml = full_xml if lean is None else lean_push2d_xml(lean)
    mj_model = mujoco.MjModel.from_xml_string(xml)
    n_substeps = 100 if lean is None else int(round(1.0 / lean.timestep))
    qpos_ids, qvel_ids, limits = arm_joints(mj_model)
    geom_ids = np.array([mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ROBOT_GEOMS])

    def qadr(name):
        return int(mj_model.jnt_qposadr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)])

    def bid(name):
        return int(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, name))

    return Push2D(
        name="push2d", mj_model=mj_model, mjx_model=mjx.put_model(mj_model), mjcf_xml=xml, preset=preset,
        robot_qpos_ids=qpos_ids, robot_qvel_ids=qvel_ids, joint_limits=limits, robot_geom_ids=geom_ids,
        gripper_dim=0, obs_size=20, n_substeps=n_substeps, planner_xml="" if lean is None else full_xml,
        physics=lean,
        box_body=bid("box"), target_body=bid("target"), fingertip_body=bid("fingertip"),
        fingertip_site=int(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "fingertip")),
        box_qpos=(qadr("box_x"), qadr("box_y")), target_qpos=(qadr("target_x"), qadr("target_y")),
    )


def cpu_step(env: Push2D, d: mujoco.MjData, target: np.ndarray, integral: np.ndarray,
             model: mujoco.MjModel | None = None, q_ref: np.ndarray | None = None) -> np.ndarray:
    """One env step of the CPU twin `d` towards `target` ((dof,)), same controller as `Push2D._control`.

    `integral` (dof,) is the controller memory (`EnvState.ctrl_state`); returns its new value. `model`
    replaces `env.mj_model` (e.g. the same scene with another integrator). `q_ref` (dof,): the integral
    term's reference (default: the joints at the step's start; see `Env.step`).
    """
    m, qi, vi = model or env.mj_model, env.robot_qpos_ids, env.robot_qvel_ids
    target = np.asarray(target, np.float64)[: env.dof]
    q_ref = d.qpos[qi].copy() if q_ref is None else np.asarray(q_ref, np.float64).copy()
    integral = np.asarray(integral, np.float64).copy()
    for _ in range(env.n_substeps):
        q, qd = d.qpos[qi], d.qvel[vi]
        integral = I_DECAY * integral + KI * (q_ref - q)
        d.ctrl[:] = np.clip(KP * (target - q) - KD * qd + integral, -1.0, 1.0)
        mujoco.mj_step(m, d)
    d.qpos[qi] = np.clip(d.qpos[qi], env.joint_limits[:, 0], env.joint_limits[:, 1])
    mujoco.mj_kinematics(m, d)
    return integral

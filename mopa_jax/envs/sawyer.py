"""Shared Sawyer task pieces: controller, reset noise, robot observation, planner spec, CPU twin step.

The three Sawyer tasks (paper Sec. 4.1, Fig. 3b-d; the original's `env/sawyer/sawyer.py` in clvrai/mopa-rl)
drive the 7 arm joints with MuJoCo position actuators (ctrl = q_des, held for the whole 0.15 s env step: 15
implicitfast substeps of 0.01 s on the lean model, 75 Euler substeps of 0.002 s on the full one, as the
original) and add full bias compensation: before each substep `qfrc_applied[arm dofs] = qfrc_bias[arm
dofs]` of the last computed state (one substep stale, as the original; at reset, of the reset state). The MJCF comes
from
`mopa_jax.envs.sawyer_mjcf`; each task module adds its scene, observation tail and reward.

`cpu_step` runs the same controller on the CPU `mujoco.MjData` twin (tests, scripted policies, render).

Plan following is the original's (clvrai/mopa-rl, `rl/mopa_rollouts.py`): along a planner path the collector sets
q_des,k = q_des,k-1 + clip(w_k - q, +-0.05) (`mopa_jax.rollout.plan_follow_target`), which makes up for
the position servo's lag on joints moving below 0.05 rad per waypoint (a joint moving the full 0.05 still
ends ~0.044 rad short, as in the original); ctrl = q_des as for direct actions.

Physics: two models per task (`mopa_jax.envs.sawyer_mjcf`). The *full* model (`make(name, physics="full")`,
and always the planner's) runs Euler at 0.002 s with 75 substeps as the original, pyramidal friction cones
instead of the original's elliptic ones (for elliptic cones MJX's Newton solver assembles a dense
(nefc, nefc) cone Hessian with a Python loop over contacts), Newton 10 / line search 10 at tolerance 1e-8
instead of 50 / 50 / 1e-10, no noslip (MJX has none). Replaying the scripted solutions (`scripted.py`) on
CPU MuJoCo under both settings: every task succeeds at the same env step, final cube-target distance 6.6 vs
6.7 mm, can height 1.2546 vs 1.2551 m, peg-head-to-hole-bottom 2.1 vs 2.1 mm; arm joints along the
solutions within 0.007 rad (Push, Assembly) and 0.10 rad (Lift, where the arm brushes a bin wall).

The *lean* model (`make(name)`, what the MJX env simulates) uses implicitfast at 0.01 s, 15 substeps, Newton
8 / line search 8 at tolerance 1e-6, explicit contact pairs and a contact budget (`sawyer_mjcf`, `lean`).
Measured on CPU MuJoCo, lean vs full, same absolute targets (scripted solution; 100 random direct steps
q + dq_step u, u ~ U(-1, 1)):
- Push: success at step 69 vs 69, arm within 0.0047 rad, cube within 2.1 mm; random: 0.0051 rad, 0.5 mm.
- Lift: success at 101 vs 100, arm within 0.030 rad (at the bin-wall brush), can within 1.8 mm; random 0.0040.
- Assembly: success at 99 vs 99, arm within 0.0043 rad, furniture within 0.12 mm; random 0.0046 rad.
- Mean robot contact force of the scripted solutions: Push 0.12 vs 0.09 N, Lift 14.8 vs 17.0 N.
- Timestep alone (full contacts, implicitfast, random steps): 0.005 s 0.0017 rad, 0.0075 s 0.0032, 0.01 s
  0.0051 (Push), 0.0020 / 0.0028 / 0.0040 (Lift), 0.0017 / 0.0032 / 0.0046 (Assembly).
- Solver: Newton 4 / line search 6 tracked the scripted solutions as well, but a claw hitting the Push cube
  at speed (tests/envs/test_sawyer_tasks.py, hand-built press) launched the cube 1.7 cm up and 3 cm ahead
  of the full model; 6 / 8 and more end within 2 mm of it. With 8 / 8 the scripted solutions need at most
  8 / 3 / 2 iterations per substep (Push hits the cap in 0.1 % of substeps, final gradient p99 3e-4), and
  the arm stays within 3e-4 rad (Push), 2e-5 (Lift), 1e-9 (Assembly) of 50 / 50 at tolerance 1e-10.
The MJX lean model is re-checked against CPU MuJoCo on the full model in tests/envs/test_lean.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mopa_jax.config import TaskPreset
from mopa_jax.envs.base import Env
from mopa_jax.envs.lean import LeanPhysics, geom_kinds
from mopa_jax.envs.sawyer_mjcf import ARM_JOINTS
from mopa_jax.names import name_id
from mopa_jax.planner.spec import AttachedObject, PlannerSpec

CONTROL_DT = 0.15  # s per env step
N_SUBSTEPS = 75  # full model: 0.15 s control step / 0.002 s timestep
INIT_NOISE = 0.02  # std of the N(0, 0.02^2) noise on the initial arm joints
FINGER_JOINTS = ("rc_close", "lc_close")
ROBOT_OBS_SIZE = 25  # joint_pos 7, joint_vel 7, gripper_qpos 2, gripper_qvel 2, eef_pos 3, eef_quat 4


def xyzw(q_wxyz: jax.Array) -> jax.Array:
    """MuJoCo's (w, x, y, z) quaternion in the (x, y, z, w) order of the original observations."""
    return jnp.concatenate([q_wxyz[1:], q_wxyz[:1]])


@dataclass(frozen=True, eq=False)
class SawyerEnv(Env):
    """Base of the Sawyer tasks. Subclasses add `_observe`, `_reward`, `planner_spec` and ids.

    Attributes (beyond `Env`):
      init_arm_qpos: (7,) arm joint angles of the original XML's initial pose.
      finger_qpos_ids / finger_qvel_ids: (2,) the two finger slides (passive claws for Push/Assembly).
      grip_site: site id of `grip_site`.
      ee_body: body id of `right_ee_attchment` (its quaternion is the eef_quat observation).
      n_ctrl: actuators driven by `_control` (7, or 9 with the Lift fingers).
    """

    init_arm_qpos: np.ndarray = field(default_factory=lambda: np.zeros(7))
    finger_qpos_ids: np.ndarray = field(default_factory=lambda: np.zeros(2, int))
    finger_qvel_ids: np.ndarray = field(default_factory=lambda: np.zeros(2, int))
    grip_site: int = -1
    ee_body: int = -1
    n_ctrl: int = 7

    IK_BOX = ((-1.2, -1.2, 0.0), (1.2, 1.2, 2.0))  # xyz of grip_site in the world box, plus its rotation
    IK_ROT_DIMS = 3

    # ---- hooks -------------------------------------------------------------------------------------
    def _init_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        k_arm, k_task = jax.random.split(key)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        noise = INIT_NOISE * jax.random.normal(k_arm, (self.dof,))
        qpos = qpos.at[self.robot_qpos_ids].set(jnp.asarray(self.init_arm_qpos, jnp.float32) + noise)
        qpos = self._init_task_qpos(k_task, qpos)
        return qpos, jnp.zeros((self.mj_model.nv,), jnp.float32)

    def _init_task_qpos(self, key: jax.Array, qpos: jax.Array) -> jax.Array:
        """Task-specific reset randomisation of non-arm qpos entries (default: none)."""
        return qpos

    def _control(self, data, target, ctrl_state, q_ref):
        dofs = self.robot_qvel_ids
        applied = jnp.zeros_like(data.qfrc_applied).at[dofs].set(data.qfrc_bias[dofs])
        return data.replace(ctrl=target[: self.n_ctrl], qfrc_applied=applied), ctrl_state

    # ---- shared pieces ---------------------------------------------------------------------------
    def robot_obs(self, data: mjx.Data) -> jax.Array:
        """(25,) joint_pos, joint_vel, gripper_qpos, gripper_qvel, eef_pos (grip_site), eef_quat (xyzw)."""
        return jnp.concatenate([
            data.qpos[self.robot_qpos_ids], data.qvel[self.robot_qvel_ids],
            data.qpos[self.finger_qpos_ids], data.qvel[self.finger_qvel_ids],
            data.site_xpos[self.grip_site], xyzw(data.xquat[self.ee_body]),
        ])

    def make_planner_spec(self, ignored_body_pairs: tuple[tuple[str, str], ...],
                          attached: AttachedObject | None = None) -> PlannerSpec:
        p = self.preset.planner
        return PlannerSpec(
            mjcf_xml=self.full_xml, robot_qpos_ids=tuple(int(i) for i in self.robot_qpos_ids),
            joint_limits=np.asarray(self.joint_limits), dq_step=self.preset.dq_step,
            contact_threshold=p.contact_threshold, ignored_body_pairs=ignored_body_pairs,
            attached=attached, time_limit=p.time_limit, planner_range=p.range,
            ith_step_size=p.ith_step_size, ith_trials=p.ith_trials, joint_margin=p.joint_margin,
        )

    @property
    def ik_site_id(self) -> int:
        return self.grip_site

    def twin_step(self, d, target, ctrl_state, q_ref=None):
        cpu_step(self, d, target)
        return ctrl_state

    def initial_qpos(self) -> np.ndarray:
        qpos = np.array(self.mj_model.qpos0, np.float64)
        qpos[self.robot_qpos_ids] = self.init_arm_qpos
        return qpos

    def cpu_reset_qpos(self, rng: np.random.Generator) -> np.ndarray:
        return self.initial_qpos()

    def cpu_ctrl(self, d: mujoco.MjData, target: np.ndarray) -> np.ndarray:
        """The per-substep control target of the CPU twin (mirrors `_step_target`)."""
        return np.asarray(target, np.float64)[: self.n_ctrl]


def cpu_step(env: SawyerEnv, d: mujoco.MjData, target: np.ndarray) -> None:
    """One env step of the CPU twin `d` towards `target` ((action_size,)), same controller as `env.step`."""
    m = env.mj_model
    ctrl = env.cpu_ctrl(d, target)
    dofs = env.robot_qvel_ids
    for _ in range(env.n_substeps):
        d.ctrl[: env.n_ctrl] = ctrl
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[dofs] = d.qfrc_bias[dofs]
        mujoco.mj_step(m, d)
    q = d.qpos[env.robot_qpos_ids]
    d.qpos[env.robot_qpos_ids] = np.clip(q, env.joint_limits[:, 0], env.joint_limits[:, 1])
    mujoco.mj_kinematics(m, d)


def cpu_reward(env: SawyerEnv, d: mujoco.MjData) -> dict:
    """The env's own reward/success/terms evaluated on CPU twin data `d` (after `cpu_step`; one jitted call,
    `twin.twin_observe_reward`)."""
    from mopa_jax.envs.twin import twin_observe_reward

    _, reward, success, terms = jax.device_get(twin_observe_reward(env, d))
    return {"reward": float(reward), "success": bool(success), **{k: float(v) for k, v in terms.items()}}


def cpu_reset(env: SawyerEnv, qpos: np.ndarray | None = None) -> mujoco.MjData:
    """A CPU twin MjData at `qpos` (default: the noise-free initial state), zero velocity, after the full forward
    pass (as the original's `sim.forward()` at reset: the first substep's bias compensation is the reset state's,
    `Env.reset`)."""
    d = mujoco.MjData(env.mj_model)
    if qpos is None:
        qpos = env.mj_model.qpos0.copy()
        qpos[env.robot_qpos_ids] = env.init_arm_qpos
    d.qpos[:] = qpos
    mujoco.mj_forward(env.mj_model, d)
    return d


def build_sawyer(cls: type[SawyerEnv], *, name: str, xml: str, preset: TaskPreset, init_arm_qpos,
                 obs_size: int, gripper_dim: int = 0, n_ctrl: int = 7,
                 task_ids: Callable[[mujoco.MjModel], dict] = lambda m: {},
                 physics: LeanPhysics | None = None, lean: Callable[[LeanPhysics], str] | None = None) -> SawyerEnv:
    """Compile the simulated model into the CPU twin and the MJX model and fill the shared ids of a Sawyer task.

    Args:
      xml: the full MJCF (the planner's model, and the simulated one when `physics` is None).
      physics / lean: the lean settings and the task's `LeanPhysics -> lean MJCF` builder; the env then
        simulates the lean model at `physics.timestep` (round(0.15 s / timestep) substeps per env step).
      task_ids: (mj_model) -> the task's own dataclass fields (object body/site/geom ids).
    """
    sim_xml = xml if physics is None else lean(physics)
    mj_model = mujoco.MjModel.from_xml_string(sim_xml)
    n_substeps = N_SUBSTEPS if physics is None else int(round(CONTROL_DT / physics.timestep))
    if physics is not None and abs(n_substeps * physics.timestep - CONTROL_DT) > 1e-9:
        raise ValueError(f"timestep {physics.timestep} does not divide the {CONTROL_DT} s control step")

    def jid(n):
        return name_id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n)

    arm = [jid(j) for j in ARM_JOINTS]
    fingers = [jid(j) for j in FINGER_JOINTS]
    robot_geoms = np.array([g for g, k in enumerate(geom_kinds(mj_model, "base", ())) if k == "robot"], np.int32)
    return cls(
        name=name, mj_model=mj_model, mjx_model=mjx.put_model(mj_model), mjcf_xml=sim_xml, preset=preset,
        planner_xml="" if physics is None else xml, physics=physics,
        robot_qpos_ids=np.array([mj_model.jnt_qposadr[j] for j in arm]),
        robot_qvel_ids=np.array([mj_model.jnt_dofadr[j] for j in arm]),
        joint_limits=np.array([mj_model.jnt_range[j] for j in arm], np.float32),
        robot_geom_ids=robot_geoms, gripper_dim=gripper_dim, obs_size=obs_size, n_substeps=n_substeps,
        init_arm_qpos=np.asarray(init_arm_qpos, np.float32),
        finger_qpos_ids=np.array([mj_model.jnt_qposadr[j] for j in fingers]),
        finger_qvel_ids=np.array([mj_model.jnt_dofadr[j] for j in fingers]),
        grip_site=name_id(mj_model, mujoco.mjtObj.mjOBJ_SITE, "grip_site"),
        ee_body=name_id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "right_ee_attchment"),
        n_ctrl=n_ctrl, **task_ids(mj_model),
    )

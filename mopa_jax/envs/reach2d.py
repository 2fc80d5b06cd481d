"""2D Reach behind a wall (`reach2d`): a small obstructed task of mopa_jax, not one of the paper's.

Our own task, made to show the paper's claim (Sec. 1, Sec. 4.3: motion-planner actions let RL pass obstacles that
trap a direct-action policy) in a few minutes of training on a laptop CPU. The arm is 2D Push's planar 4-link arm
(`mopa_jax.envs.planar`, from clvrai/mopa-rl, `env/assets/xml/pusher_obstacle.xml`) with a sphere fingertip; it
starts stretched out along +x under a wall (x 0.14..0.46 m, y 0.088..0.112 m) and must put the fingertip on a goal
disc drawn above the wall. The wall's right end lies beyond the arm's reach and every joint is limited to
+-3.0 rad, so the only way round is past the wall's left end near the base: fold the arm, swing it over, stretch
out again. The shaped reward pulls the fingertip straight up into the wall's underside, where a direct-action
policy stalls (folding first moves it away from the goal); one planner action to a joint goal above the wall
(paper Alg. 1) takes the detour.

- Reward: `-0.1 d` per env step, d the fingertip-goal distance (m), `+ SUCCESS_REWARD` (10) and termination
  when d < SUCCESS_DISTANCE (0.05 m, the drawn disc). Observation (18): cos q, sin q, qdot (4 each), fingertip xy,
  goal xy, goal - fingertip. The preset's reward scale 10 (the SAC baseline's fixed one, README) makes the bonus
  100 in the critic target, as 2D Push's 150 x 0.2 = 30 dominates its entropy term.
- Reset: joints U(+-0.02) around the stretched pose, goal uniform in [0.23, 0.27] x [0.17, 0.21] m (a small
  region: the task is a quick demonstration, not a generalisation test).
- Control: position servos with velocity feedback in the actuator (`kp 2`, `kv 0.6` on 0.05-0.06 kg m^2 of joint
  inertia, mostly armature: ~6 rad/s, damping ratio ~0.9), ctrl = the step's joint target, 0.5 s per env step
  (a 0.2 rad step is ~87% done after one env step and settled after two). The damping
  is the actuator's own velocity term, which implicitfast integrates implicitly, so the servo does not ring at
  large timesteps (2D Push's controller adds `-20 qdot` explicitly to the ctrl, which does). No controller memory
  (`EnvState.ctrl_state` stays zero).
- Physics: the asset (the planner's model and `physics="full"`) is Euler at 0.002 s, 250 substeps. The lean model
  (`make("reach2d")`) is implicitfast at 0.05 s (10 substeps), Newton 4 / line search 4, and has 9 explicit
  pairs: the wall against links 1-3 and the fingertip (link0 cannot reach it) and the full model's 5 self pairs.
- Planner (`planner_spec`): RRT-Connect on the full model, every joint limited; contact threshold -5 mm
  (`reach2d_preset`): the servo presses a blocked arm up to ~1.5 mm into the wall, and a start state the planner
  calls invalid fails the plan, which would leave a policy pinned under the wall unable to plan its way out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mopa_jax.config import TaskPreset, reach2d_preset
from mopa_jax.envs.lean import LeanPhysics, resolve_physics
from mopa_jax.envs.planar import LINK_REACH, PlanarArmEnv, arm_joints, lean_planar_xml
from mopa_jax.planner.spec import PlannerSpec

ASSET = Path(__file__).parent / "assets" / "reach2d.xml"

CONTROL_DT = 0.5
SUCCESS_DISTANCE = 0.05
SUCCESS_REWARD = 10.0
DISTANCE_WEIGHT = 0.1
GOAL_LOW = np.array([0.23, 0.17], np.float32)
GOAL_HIGH = np.array([0.27, 0.21], np.float32)
QPOS_NOISE = 0.02
ROBOT_GEOMS = ("link0", "link1", "link2", "link3", "fingertip")
OBSTACLES = ("wall",)
REACH = {**LINK_REACH, "fingertip": 0.425}  # 0.41 m to the tip's centre plus its 0.015 m radius
LEAN_PHYSICS = LeanPhysics(timestep=0.05, iterations=4, ls_iterations=4, tolerance=1e-6)


@dataclass(frozen=True, eq=False)
class Reach2D(PlanarArmEnv):
    """The 2D Reach task; build it with `make_reach2d` or `mopa_jax.envs.make("reach2d")`."""

    # The shaping -0.1 d is <= 0 (equal at d = 0): no step earns more than 0 before the success bonus.
    MAX_STEP_REWARD = 0.0

    target_qpos: tuple[int, int] = (4, 5)

    def _init_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        k_goal, k_q = jax.random.split(key)
        goal = jax.random.uniform(k_goal, (2,), minval=GOAL_LOW, maxval=GOAL_HIGH)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        qpos = qpos.at[self.robot_qpos_ids].add(
            jax.random.uniform(k_q, (self.dof,), minval=-QPOS_NOISE, maxval=QPOS_NOISE))
        qpos = qpos.at[np.array(self.target_qpos)].set(goal)
        return qpos, jnp.zeros((self.mj_model.nv,), jnp.float32)

    def _control(self, data, target, ctrl_state, q_ref):
        return data.replace(ctrl=target[: self.dof]), ctrl_state

    def _observe(self, data: mjx.Data) -> jax.Array:
        tip = data.site_xpos[self.fingertip_site, :2]
        goal = data.qpos[np.array(self.target_qpos)]
        return jnp.concatenate([self._arm_obs(data), tip, goal, goal - tip]).astype(jnp.float32)

    def _reward(self, data: mjx.Data):
        tip = data.site_xpos[self.fingertip_site, :2]
        d = jnp.linalg.norm(data.qpos[np.array(self.target_qpos)] - tip)
        success = d < SUCCESS_DISTANCE
        bonus = jnp.where(success, SUCCESS_REWARD, 0.0)
        return -DISTANCE_WEIGHT * d + bonus, success, {
            "distance": -DISTANCE_WEIGHT * d, "success_bonus": bonus, "dist_fingertip_goal": d}

    def planner_spec(self) -> PlannerSpec:
        return PlannerSpec(
            mjcf_xml=self.full_xml, robot_qpos_ids=tuple(int(i) for i in self.robot_qpos_ids),
            joint_limits=np.asarray(self.joint_limits), dq_step=self.preset.dq_step,
            contact_threshold=self.preset.planner.contact_threshold,
            time_limit=self.preset.planner.time_limit, planner_range=self.preset.planner.range,
            ith_step_size=self.preset.planner.ith_step_size, ith_trials=self.preset.planner.ith_trials,
            joint_margin=self.preset.planner.joint_margin,
        )

    def twin_step(self, d, target, ctrl_state, q_ref=None):
        cpu_step(self, d, target)
        return np.asarray(ctrl_state, np.float64)

    def initial_qpos(self) -> np.ndarray:
        qpos = np.array(self.mj_model.qpos0, np.float64)
        qpos[list(self.target_qpos)] = 0.5 * (GOAL_LOW + GOAL_HIGH)
        return qpos

    def cpu_reset_qpos(self, rng: np.random.Generator) -> np.ndarray:
        """The stretched pose with the goal drawn in its region (as `_init_qpos_qvel`, without the joint noise)."""
        qpos = np.array(self.mj_model.qpos0, np.float64)
        qpos[list(self.target_qpos)] = rng.uniform(GOAL_LOW, GOAL_HIGH)
        return qpos


def lean_reach2d_xml(physics: LeanPhysics = LEAN_PHYSICS) -> str:
    """The lean simulation MJCF of 2D Reach (module docstring)."""
    return lean_planar_xml(ASSET.read_text(), OBSTACLES, physics, reach=REACH)


def make_reach2d(preset: TaskPreset | None = None, physics: str | LeanPhysics | dict = "lean") -> Reach2D:
    """Build the 2D Reach env (MJX model + CPU twin) with `preset` (default `reach2d_preset()`).

    `physics`: "lean" (default, `LEAN_PHYSICS`), "full" (the asset as it is, which the planner always uses), a
    `LeanPhysics` or a dict of its fields overriding `LEAN_PHYSICS`.
    """
    preset = preset or reach2d_preset()
    lean = resolve_physics(physics, LEAN_PHYSICS)
    full_xml = ASSET.read_text()
    xml = full_xml if lean is None else lean_reach2d_xml(lean)
    m = mujoco.MjModel.from_xml_string(xml)
    qpos_ids, qvel_ids, limits = arm_joints(m)

    def qadr(name):
        return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)])

    return Reach2D(
        name="reach2d", mj_model=m, mjx_model=mjx.put_model(m), mjcf_xml=xml, preset=preset,
        robot_qpos_ids=qpos_ids, robot_qvel_ids=qvel_ids, joint_limits=limits,
        robot_geom_ids=np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ROBOT_GEOMS]),
        gripper_dim=0, obs_size=18, n_substeps=int(round(CONTROL_DT / m.opt.timestep)),
        planner_xml="" if lean is None else full_xml, physics=lean,
        fingertip_site=int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "fingertip")),
        fingertip_body=int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "fingertip")),
        target_qpos=(qadr("target_x"), qadr("target_y")),
    )


def cpu_reset(env: Reach2D, qpos: np.ndarray) -> mujoco.MjData:
    """A CPU twin state at `qpos` (nq,), at rest, forward-computed."""
    d = mujoco.MjData(env.mj_model)
    d.qpos[:] = qpos
    d.ctrl[:] = np.asarray(qpos)[env.robot_qpos_ids]
    mujoco.mj_forward(env.mj_model, d)
    return d


def cpu_step(env: Reach2D, d: mujoco.MjData, target: np.ndarray, model: mujoco.MjModel | None = None) -> None:
    """One env step of the CPU twin `d` towards `target` ((dof,)), the controller of `Reach2D._control`."""
    m = model or env.mj_model
    d.ctrl[:] = np.asarray(target, np.float64)[: env.dof]
    for _ in range(env.n_substeps):
        mujoco.mj_step(m, d)
    qi = env.robot_qpos_ids
    d.qpos[qi] = np.clip(d.qpos[qi], env.joint_limits[:, 0], env.joint_limits[:, 1])
    mujoco.mj_kinematics(m, d)


def cpu_reward(env: Reach2D, d: mujoco.MjData) -> dict:
    """Reward, success and fingertip-goal distance of the CPU state `d` (after kinematics), as `Reach2D._reward`."""
    dist = float(np.linalg.norm(d.qpos[list(env.target_qpos)] - d.site_xpos[env.fingertip_site, :2]))
    success = dist < SUCCESS_DISTANCE
    reward = -DISTANCE_WEIGHT * dist + (SUCCESS_REWARD if success else 0.0)
    return {"reward": reward, "success": success, "dist_fingertip_goal": dist}

"""The task API shared by every MoPA task: `Env`, `EnvState`, contact force and auto-reset.

An `Env` is a frozen object holding the MJX model and its CPU `mujoco.MjModel` twin (built from the
same MJCF; the planner uses the CPU one). `reset(key)` and `step(state, target)` are pure functions
of one environment; batch them with `jax.vmap` (see `batch_reset` / `batch_step`). `step` takes an
absolute joint target for the robot joints (plus raw gripper commands for tasks with a gripper),
runs the task's controller for `n_substeps` physics steps with `lax.scan`, hard-clips limited robot
joints into their range as the original does after every env step (clvrai/mopa-rl,
`env/base.py`, `_do_simulation`), and
computes reward, success and termination.

Task modules subclass `Env` and implement the hooks `_init_qpos_qvel`, `_control`, `_observe` and
`_reward` (plus `planner_spec`), each written for a single environment.

Plan following: `step` takes the joint target as given. The original's plan-following rule (the desired
state carries over within a plan, `q_des,k = q_des,k-1 + clip(w_k - q, +-s)`; clvrai/mopa-rl,
`rl/mopa_rollouts.py`)
is applied by the collector (`mopa_jax.rollout.plan_follow_target`); `PLAN_INCREMENT_CLIP` says whether
the task clips that increment (Sawyer: yes, 2D Push: no), and `q_ref` passes the previous desired state
to controllers that use it (the 2D Push integral term).

Physics instability: a step whose qpos or qvel is not finite ends the episode as truncated (reward 0, the
previous observation kept, contact force 0, reward terms 0), and the auto-reset starts a new one. So the
learner never sees a NaN; the transition bootstraps from the kept observation unless the trainer stores
truncations as terminal (`timeout_terminal`). The original caught MuJoCo's simulation exception, reset the
env and ended the episode (stored as terminal, as its timeouts); MJX raises nothing, hence the check.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mopa_jax.config import TaskPreset
from mopa_jax.envs.lean import overflow_detector
from mopa_jax.planner.spec import PlannerSpec


@struct.dataclass
class EnvState:
    """State of one environment (a pytree; batched states carry a leading batch axis).

    Attributes:
      mjx_data: the MJX physics state.
      obs: (obs_size,) observation after the last step (after an auto-reset, the new episode's).
      final_obs: (obs_size,) observation the last step produced, before any auto-reset.
      reward: () reward of the last step.
      done: () episode ended at the last step (success, time limit or instability).
      truncated: () the episode ended by the time limit or a physics instability, not by success.
      success: () the task's success condition held after the last step.
      step_count: () env steps taken in this episode.
      time_limit: () int32 the episode's step limit (the preset's horizon). Data, not a constant of the
        compiled step, so one physics program serves every horizon (`Env.shared_physics`); an auto-reset
        keeps it.
      contact_force: () summed normal contact force on robot geoms at the end of the last step (N).
      contact_overflow: () bool: in some substep of the last step the lean model's contact budget may
        have dropped a touching contact (`mopa_jax.envs.lean.overflow_detector`; always False for a model
        without a budget). Its batch mean is the fraction of env steps that hit the budget.
      ctrl_state: (dof,) controller memory (the 2D Push integral term; zeros for other tasks).
      reward_terms: named reward components of the last step (fixed keys per task); after an auto-reset,
        the new episode's (zeros, as `reset` gives), like `obs`: Sawyer Lift's "grasped" term is the
        planner's grasp flag at the next decision, which must not carry over into a new episode.
      key: PRNG key used by auto-reset.
    """

    mjx_data: mjx.Data
    obs: jax.Array
    final_obs: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    success: jax.Array
    step_count: jax.Array
    time_limit: jax.Array
    contact_force: jax.Array
    contact_overflow: jax.Array
    ctrl_state: jax.Array
    reward_terms: dict[str, jax.Array]
    key: jax.Array


@dataclass(frozen=True, eq=False)
class Env:
    """A MoPA task: models, ids looked up once, the task's preset, and pure reset/step.

    Attributes:
      name: registry name (e.g. "push2d").
      mj_model: CPU MuJoCo twin of the MJX model (same MJCF: the lean model unless built with
        physics="full").
      mjx_model: the device model.
      mjcf_xml: the MJCF source both models were compiled from.
      preset: the task's MoPA preset (paper Table 2), with overrides applied.
      robot_qpos_ids / robot_qvel_ids: (dof,) indices of the planned robot joints.
      joint_limits: (dof, 2) limits of those joints; (-inf, inf) for an unlimited joint.
      robot_geom_ids: geoms that belong to the robot (for contact force and collision rules).
      gripper_dim: extra raw gripper entries in the action/target (1 for Sawyer Lift, else 0).
      obs_size: length of the observation vector.
      n_substeps: physics steps per env step.
      planner_xml: the full model's MJCF (original collision semantics), which the planner checks
        against; "" means `mjcf_xml` is the full model.
      physics: the `LeanPhysics` of a lean model, None for the full model.
      shared_physics: the env whose compiled reset and step this one uses: the same task, physics and options
        at the preset's default horizon, which differs from this one only in `preset.horizon` (the time
        limit is `EnvState` data). None: this env is its own (`physics_env`).
    """

    # Whether the plan-following increment w_k - q is clipped to +-dq_step (the original's Sawyer envs);
    # 2D Push sets False (its original passes the increment unclipped). A class constant, not a field.
    PLAN_INCREMENT_CLIP = True
    # Task facts of the subclasses (class constants, not fields): the default render camera; the end-effector
    # action's Cartesian box (lo, hi) of the IK site (`ik.make_ik_space`; its length is the position dims, None:
    # no IK) and its rotation dims (0 or 3).
    RENDER_CAMERA = "frontview"
    IK_BOX = None  # ((lo, ...), (hi, ...)) in subclasses
    IK_ROT_DIMS = 0
    # The largest shaped reward of one env step before any success bonus (the task's `_reward` without its
    # success term): the Q bound `max_step_reward * reward_scale / (1 - gamma)` of a run that has not succeeded
    # yet (`train_config.TrainConfig.q_bound`). Each task sets it from its reward's formula.
    MAX_STEP_REWARD = float("nan")

    name: str
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    mjcf_xml: str
    preset: TaskPreset
    robot_qpos_ids: np.ndarray
    robot_qvel_ids: np.ndarray
    joint_limits: np.ndarray
    robot_geom_ids: np.ndarray
    gripper_dim: int
    obs_size: int
    n_substeps: int
    planner_xml: str = ""
    physics: Any = None
    shared_physics: "Env | None" = None

    # ---- derived facts -------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        """Number of planned robot joints."""
        return int(len(self.robot_qpos_ids))

    @property
    def action_size(self) -> int:
        """Length of the policy action: robot joints plus gripper entries."""
        return self.dof + self.gripper_dim

    @property
    def horizon(self) -> int:
        return self.preset.horizon

    @property
    def max_step_reward(self) -> float:
        """The task's largest shaped reward of one env step before the success bonus (`MAX_STEP_REWARD`)."""
        return float(self.MAX_STEP_REWARD)

    @property
    def physics_env(self) -> "Env":
        """The env object that keys this env's compiled reset / step (`shared_physics`, else itself)."""
        return self.shared_physics or self

    def with_horizon(self, horizon: int) -> "Env":
        """This task with episodes of `horizon` env steps, sharing the models and compiled physics."""
        base = self.physics_env
        if horizon == base.horizon:
            return base
        return dataclasses.replace(base, preset=base.preset.replace(horizon=horizon), shared_physics=base)

    @property
    def dq_step(self) -> float:
        """The largest joint step per env step (the preset's): plan following clips to it, the planner resamples
        paths at it. The action spaces (dq_step, dq_mp, omega) are the action modes' (`action_modes.joint_space`)."""
        return self.preset.dq_step

    @property
    def full_xml(self) -> str:
        """The full model's MJCF (the planner's collision model)."""
        return self.planner_xml or self.mjcf_xml

    @functools.cached_property
    def _overflow(self) -> Callable[[mjx.Data], jax.Array]:
        return overflow_detector(self.mj_model)

    @property
    def control_dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.mj_model.opt.timestep) * self.n_substeps

    # ---- task hooks (single environment) ---------------------------------------------------------
    def _init_qpos_qvel(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Initial (nq,) qpos and (nv,) qvel of a new episode."""
        raise NotImplementedError

    def _step_target(self, data: mjx.Data, target: jax.Array) -> jax.Array:
        """Turn the step's target into the per-substep control target, once per env step (default: as is).

        Sawyer Lift uses it to add the raw gripper command to the finger positions at the start of the
        step, as the original does.
        """
        return target

    def _control(self, data: mjx.Data, target: jax.Array, ctrl_state: jax.Array,
                 q_ref: jax.Array) -> tuple[mjx.Data, jax.Array]:
        """Set ctrl / qfrc_applied for one physics substep; returns (data, ctrl_state)."""
        raise NotImplementedError

    def _observe(self, data: mjx.Data) -> jax.Array:
        """(obs_size,) observation of a forward-computed state."""
        raise NotImplementedError

    def _reward(self, data: mjx.Data) -> tuple[jax.Array, jax.Array, dict[str, jax.Array]]:
        """(reward, success, named terms) of a forward-computed state; the reward includes the success bonus."""
        raise NotImplementedError

    def planner_spec(self) -> PlannerSpec:
        """Plain data for the motion planner workers."""
        raise NotImplementedError

    @property
    def ik_site_id(self) -> int:
        """The site the end-effector actions move (`mopa_jax.ik`); -1: none."""
        return -1

    def twin_step(self, d: mujoco.MjData, target: np.ndarray, ctrl_state: np.ndarray,
                  q_ref: np.ndarray | None = None) -> np.ndarray:
        """One env step of the CPU twin `d` towards `target` ((action_size,)) with the task's controller (reference
        `q_ref`, see `step`); returns the new controller memory (`EnvState.ctrl_state`)."""
        raise NotImplementedError

    def initial_qpos(self) -> np.ndarray:
        """(nq,) float64 noise-free initial state of the task (for pictures)."""
        return np.array(self.mj_model.qpos0, np.float64)

    def cpu_reset_qpos(self, rng: np.random.Generator) -> np.ndarray:
        """(nq,) float64 start layout drawn with numpy `rng` (planner benchmarks): the initial pose, with the
        objects the task places at random drawn where it does so on CPU (default: none, `initial_qpos`)."""
        return np.array(self.mj_model.qpos0, np.float64)

    # ---- pure API ------------------------------------------------------------------------------
    def reset(self, key: jax.Array, time_limit: jax.Array | int | None = None) -> EnvState:
        """A new episode. `key`: PRNG key; `time_limit`: its step limit (default the preset's horizon). Pure;
        jit/vmap it."""
        key, data = self._fresh_data(key)
        data = self._at_reset(mjx.kinematics(self.mjx_model, data))
        return self._fresh_state(key, data, time_limit)

    def step(self, state: EnvState, target: jax.Array, q_ref: jax.Array | None = None) -> EnvState:
        """One env step towards `target` ((action_size,): absolute robot joint targets, then raw gripper commands).

        `q_ref` (dof,): the controller's reference joints for this step (the original's `prev_state`: the
        previous desired state while following a plan); default the measured joints at the step's start.
        """
        data, rest = self._simulate(state, target, q_ref)
        return self._stepped_state(state, mjx.kinematics(self.mjx_model, data), *rest)

    # The two halves of `reset` and `step` around their `mjx.kinematics`, so that `autoreset_step` runs the
    # positions of the stepped and of the fresh episode through one kinematics call (traced and compiled once).
    def _fresh_data(self, key: jax.Array) -> tuple[jax.Array, mjx.Data]:
        """(the episode's key, its initial data before kinematics)."""
        key, init_key = jax.random.split(key)
        qpos, qvel = self._init_qpos_qvel(init_key)
        return key, mjx.make_data(self.mjx_model).replace(qpos=qpos, qvel=qvel)

    def _at_reset(self, data: mjx.Data) -> mjx.Data:
        """The forward quantities of a kinematics-computed fresh state that the first substep's controller reads:
        the bias force (gravity, Coriolis), which the Sawyer controller feeds back (`qfrc_applied = qfrc_bias`).
        The original calls `sim.forward()` at reset; `mjx.step` recomputes everything else before it is read, so
        this gives the first substep the same inputs as a full `mjx.forward` (without compiling a second collision
        and solver pass). Without it `qfrc_bias` is 0 on the first substep of every episode and the arm sags
        about 6 mrad in the first env step (tests/envs/test_lean.py)."""
        return mjx.rne(self.mjx_model, mjx.com_vel(self.mjx_model, mjx.com_pos(self.mjx_model, data)))

    def _fresh_state(self, key: jax.Array, data: mjx.Data, time_limit: jax.Array | int | None) -> EnvState:
        """The new episode's state from its kinematics-computed initial `data`."""
        obs = self._observe(data)
        reward, success, terms = self._reward(data)
        zero = jnp.zeros((), jnp.float32)
        false = jnp.zeros((), bool)
        return EnvState(
            mjx_data=data, obs=obs, final_obs=obs, reward=zero, done=false, truncated=false,
            success=false, step_count=jnp.zeros((), jnp.int32),
            time_limit=jnp.asarray(self.horizon if time_limit is None else time_limit, jnp.int32),
            contact_force=zero, contact_overflow=false,
            ctrl_state=jnp.zeros((self.dof,), jnp.float32),
            reward_terms=jax.tree.map(jnp.zeros_like, terms), key=key,
        )

    def _simulate(self, state: EnvState, target: jax.Array, q_ref: jax.Array | None
                  ) -> tuple[mjx.Data, tuple[jax.Array, jax.Array, jax.Array]]:
        """The step's substeps, its robot contact force and the joint clip: (data before kinematics,
        (ctrl_state, contact-budget overflow, contact force))."""
        data0 = state.mjx_data
        target = self._step_target(data0, jnp.asarray(target, jnp.float32))
        q_ref = data0.qpos[self.robot_qpos_ids] if q_ref is None else jnp.asarray(q_ref, jnp.float32)

        def substep(carry, _):
            data, ctrl_state, overflow = carry
            data, ctrl_state = self._control(data, target, ctrl_state, q_ref)
            data = mjx.step(self.mjx_model, data)
            return (data, ctrl_state, overflow | self._overflow(data)), None

        (data, ctrl_state, overflow), _ = jax.lax.scan(
            substep, (data0, state.ctrl_state, jnp.zeros((), bool)), None, length=self.n_substeps)
        force = robot_contact_force(self.mjx_model, data, self.robot_geom_ids)
        return self._clip_robot_joints(data), (ctrl_state, overflow, force)

    def _stepped_state(self, state: EnvState, data: mjx.Data, ctrl_state: jax.Array, overflow: jax.Array,
                       force: jax.Array) -> EnvState:
        """`state` after the step that ended in the kinematics-computed `data`."""
        unstable = ~(jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel)))
        obs = self._observe(data)
        reward, success, terms = self._reward(data)
        step_count = state.step_count + 1
        timeout = step_count >= state.time_limit
        truncated = (timeout & ~success) | unstable
        done = success | truncated
        # A NaN state ends the episode; keep finite numbers in the outputs so the learner is never poisoned.
        obs = jnp.where(unstable, state.obs, obs)
        reward = jnp.where(unstable, 0.0, reward)
        success = success & ~unstable
        return state.replace(
            mjx_data=data, obs=obs, final_obs=obs, reward=reward.astype(jnp.float32), done=done,
            truncated=truncated, success=success, step_count=step_count,
            contact_force=jnp.where(unstable, 0.0, force), contact_overflow=overflow, ctrl_state=ctrl_state,
            reward_terms=jax.tree.map(lambda t: jnp.where(unstable, 0.0, t), terms),
        )

    def _clip_robot_joints(self, data: mjx.Data) -> mjx.Data:
        """Hard-clip limited robot joints into range (the original does this after every env step)."""
        lo, hi = self.joint_limits[:, 0], self.joint_limits[:, 1]
        q = data.qpos[self.robot_qpos_ids]
        return data.replace(qpos=data.qpos.at[self.robot_qpos_ids].set(jnp.clip(q, lo, hi)))


def robot_contact_force(m: mjx.Model, d: mjx.Data, robot_geom_ids: np.ndarray) -> jax.Array:
    """Summed normal force (N) of the active contacts that involve a robot geom.

    Reads the constraint forces of the last solver call (pyramidal cones: the normal force is the sum
    of the pyramid edge forces; elliptic: the first row of the contact).
    """
    contact = d._impl.contact
    if contact.geom.shape[0] == 0:
        return jnp.zeros((), jnp.float32)
    efc_force = d._impl.efc_force
    is_robot = jnp.isin(contact.geom, jnp.asarray(robot_geom_ids)).any(axis=-1)
    addr = contact.efc_address
    if m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL:
        n_rows = jnp.maximum(2 * (contact.dim - 1), 1)
        max_rows = 2 * (int(np.max(np.asarray(m.geom_condim))) - 1) if m.ngeom else 1
        max_rows = max(max_rows, 1)
        offsets = jnp.arange(max_rows)
        rows = addr[:, None] + offsets[None, :]
        valid = (offsets[None, :] < n_rows[:, None]) & (addr[:, None] >= 0)
        forces = jnp.where(valid, efc_force[jnp.clip(rows, 0, efc_force.shape[0] - 1)], 0.0)
        normal = forces.sum(axis=-1)
    else:
        normal = jnp.where(addr >= 0, efc_force[jnp.clip(addr, 0, efc_force.shape[0] - 1)], 0.0)
    active = (contact.dist <= 0.0) & (addr >= 0) & is_robot
    return jnp.sum(jnp.where(active, normal, 0.0)).astype(jnp.float32)


# ---- batching and auto-reset ------------------------------------------------------------------------
def batch_reset(env: Env, key: jax.Array, num_envs: int) -> EnvState:
    """Reset `num_envs` environments: an EnvState with a leading (num_envs,) axis.

    The vmapped reset is one jitted function per physics (`Env.physics_env`; the time limit is an
    argument), so every caller (each algorithm's `rollout.init_rollout` and each shape query of it among
    them, at any horizon) traces the MJX reset once per task and batch size, not once per call.
    """
    return _vmapped_reset(env.physics_env)(jax.random.split(key, num_envs), jnp.int32(env.horizon))


@functools.lru_cache(maxsize=64)
def _vmapped_reset(env: Env):
    return jax.jit(jax.vmap(env.reset, in_axes=(0, None)))


def autoreset_step(env: Env, state: EnvState, target: jax.Array, q_ref: jax.Array | None = None) -> EnvState:
    """`env.step` (with `q_ref`, see `Env.step`), then a fresh episode where the step ended one (single env; vmap it).

    `final_obs` keeps the observation the step produced, for the transition's next_obs; `obs`,
    `mjx_data`, `step_count`, `ctrl_state` and `reward_terms` belong to the new episode when `done`.
    Reward, done, truncated, success and contact force describe the step that was taken.

    The same values as `env.step` then `env.reset(state.key, state.time_limit)`: the new episode is the reset of
    the state's key, and the state's next key is that reset's (the first half of its split) whether the episode
    ended or not. So a state about to reach its time limit, stepped, is `reset(key)`: the trainer's batch reset
    runs this way through the compiled step (`rollout.compile_reset`). The stepped and the fresh positions go
    through one (vmapped) `mjx.kinematics` call, so the program holds one kinematics pass, not two.
    """
    data, rest = env._simulate(state, target, q_ref)
    key, fresh_data = env._fresh_data(state.key)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), data, fresh_data)
    both = jax.vmap(lambda d: mjx.kinematics(env.mjx_model, d))(both)
    data, fresh_data = (jax.tree.map(lambda x, i=i: x[i], both) for i in (0, 1))
    fresh_data = env._at_reset(fresh_data)
    stepped = env._stepped_state(state, data, *rest)
    fresh = env._fresh_state(key, fresh_data, state.time_limit)

    def pick(new, old):
        return jnp.where(stepped.done, new, old)

    data = jax.tree.map(pick, fresh.mjx_data, stepped.mjx_data)
    return stepped.replace(
        mjx_data=data, obs=pick(fresh.obs, stepped.obs), step_count=pick(fresh.step_count, stepped.step_count),
        ctrl_state=pick(fresh.ctrl_state, stepped.ctrl_state),
        reward_terms=jax.tree.map(pick, fresh.reward_terms, stepped.reward_terms), key=key,
    )


def expiring_state(env: Env, key: jax.Array, time_limit: jax.Array) -> EnvState:
    """A placeholder state whose next step reaches `time_limit`, with PRNG key `key`: `autoreset_step` of it is
    `env.reset(key, time_limit)` (with the stepped fields: reward, done, ...). The model's default data
    (`mjx.make_data`: qpos0, at rest) and zeros elsewhere; no MJX computation, so jitted it compiles in well under
    a second."""
    data = mjx.make_data(env.mjx_model)
    shapes = jax.eval_shape(env._fresh_state, key, data, time_limit)
    state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    limit = jnp.asarray(time_limit, jnp.int32)
    return state.replace(mjx_data=data, step_count=limit - 1, time_limit=limit, key=key)


def batch_step(env: Env, state: EnvState, targets: jax.Array) -> EnvState:
    """Auto-resetting step of a batch: `targets` is (num_envs, action_size)."""
    return jax.vmap(lambda s, t: autoreset_step(env, s, t))(state, targets)

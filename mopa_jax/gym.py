"""Gymnasium front ends: `make_gym(name)` over the CPU MuJoCo twin, `make_gym_vec(name, n)` over batched MJX.

Importing this module registers the tasks with Gymnasium:

    mopa_jax/Push2D-v0  mopa_jax/Reach2D-v0  mopa_jax/SawyerPush-v0  mopa_jax/SawyerLift-v0  mopa_jax/SawyerAssembly-v0

(`gymnasium.make("mopa_jax.gym:mopa_jax/Push2D-v0")` imports it for you). Every env takes the
task's preset overrides (`horizon=...`, `dq_step=...`) as keyword arguments.

- `MopaEnv` (a `gymnasium.Env`) runs one episode on the task's CPU `mujoco.MjData` twin with the task's
  own controller (`sawyer.cpu_step`, `push2d.cpu_step`, `reach2d.cpu_step`); observation and reward come from the
  task's own
  `_observe` / `_reward` (jitted once per task), so they equal the MJX env's. The action is the policy
  output u in [-1, 1]^action_size, mapped by the trainer's action modes (`mopa_jax.action_modes`): joint
  entries become MoPA's direct step `clip(f(u), -dq_step, dq_step)` of Eq. (1) (paper Sec. 3.3, `MopaJoint`),
  or `dq_step * u` with `direct_scale_by_omega=False` (the SAC baseline's, `DirectJoint`); gripper entries
  (Sawyer Lift) pass through raw. `terminated` is success, `truncated` the horizon or a physics instability.
- `MotionPlannerWrapper` adds MoPA's routing (paper Alg. 1) with the trainer's `ActionMode.route` (float32, as
  on the device): an action with `max_j |u_j| > omega` asks our `MotionPlanner` for a path to `q + f(u)` and
  executes it one waypoint per env step inside one wrapper step (reward = the undiscounted sum;
  `info["option_steps"]` = H, `info["option_return"]` = sum gamma^k r_k, the semi-MDP reward the trainer
  stores). The path is followed with the collector's own rule (`mopa_jax.rollout.plan_follow_target`,
  jitted once per task): the desired joints carry over along the path, the first step's reference being the
  measured joints. A failed plan holds the joints (and the fingers) for one step, as the trainer does; no path
  is cut.
- `MopaVectorEnv` (a `gymnasium.vector.VectorEnv`) steps `num_envs` MJX envs under one `jax.jit`, with the
  same direct action mapping and same-step auto-reset (`info["final_obs"]`, Gymnasium's SAME_STEP mode).
  Routing a batch through the planner pool is the trainer's job (`mopa_jax.rollout`), not this wrapper's.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from mopa_jax.action_modes import ActionMode, DirectJoint, MopaJoint, joint_space
from mopa_jax.envs import TASK_NAMES, Env, EnvState, make
from mopa_jax.envs.twin import twin_observe_reward
from mopa_jax.parallel import make_mesh, split_leading
from mopa_jax.planner.path import fit_path
from mopa_jax.rollout import compile_reset, compile_step_envs, plan_follow_target

# registry name -> Gymnasium id
GYM_IDS: dict[str, str] = {
    "push2d": "mopa_jax/Push2D-v0",
    "reach2d": "mopa_jax/Reach2D-v0",
    "sawyer_push": "mopa_jax/SawyerPush-v0",
    "sawyer_lift": "mopa_jax/SawyerLift-v0",
    "sawyer_assembly": "mopa_jax/SawyerAssembly-v0",
}
_BADQACC = int(mujoco.mjtWarning.mjWARN_BADQACC)


@functools.cache
def _task(name: str, overrides: tuple[tuple[str, Any], ...]) -> Env:
    """One `Env` per (task, overrides), shared by every Gymnasium env built from it (its jits are reused)."""
    return make(name, **dict(overrides))


def _task_name(name: str) -> str:
    for task, gym_id in GYM_IDS.items():
        if name in (task, gym_id):
            return task
    raise ValueError(f"unknown task {name!r}; valid: {', '.join(TASK_NAMES)} or {', '.join(GYM_IDS.values())}")


def joint_mode(env: Env, direct_scale_by_omega: bool = True) -> ActionMode:
    """The action mode of a Gymnasium env: MoPA's (`MopaJoint`) or, with `direct_scale_by_omega=False`, the SAC
    baseline's (`DirectJoint`), on the task preset's action space."""
    return (MopaJoint if direct_scale_by_omega else DirectJoint)(joint_space(env))


def direct_targets(env: Env, mode: ActionMode, q: jax.Array, u: jax.Array) -> jax.Array:
    """Absolute env-step targets (..., action_size) for policy outputs `u` (..., action_size) at joints `q` (..., dof).

    The joints move to `mode`'s direct target (MoPA: by `clip(f(u), -dq_step, dq_step)`, SAC: by
    `dq_step * clip(u)`), clipped into the joint limits; gripper entries pass through (u is clipped to [-1, 1]).
    """
    u = jnp.clip(jnp.asarray(u, jnp.float32), -1.0, 1.0)
    routing = mode.route(env, None, u, jnp.ones(u.shape[:-1], bool), q)
    return jnp.concatenate([routing.target, routing.gripper], axis=-1)


@functools.cache
def _cpu_functions(env: Env, mode: ActionMode):
    """Jitted (init qpos/qvel from a key, routing (q, u) -> `action_modes.Routing`) of `env` and `mode` (one env;
    its direct step target is the routing's target and gripper, as in `direct_targets`)."""

    def init(key):
        return env._init_qpos_qvel(jax.random.split(key)[1])  # the same split as `Env.reset`

    def route(q, u):
        return mode.route(env, None, jnp.clip(jnp.asarray(u, jnp.float32), -1.0, 1.0), jnp.bool_(True), q)

    return jax.jit(init), jax.jit(route)


@functools.cache
def _plan_follow(env: Env):
    """The collector's plan-following target (`rollout.plan_follow_target`) of `env`, jitted: (q, waypoint,
    q_prev) -> desired joints, float32 as on the device."""
    return jax.jit(functools.partial(plan_follow_target, env))


def cpu_contact_force(env: Env, d: mujoco.MjData) -> float:
    """Summed normal force (N) of the touching contacts that involve a robot geom (as `base.robot_contact_force`)."""
    robot = np.asarray(env.robot_geom_ids)
    force, total = np.zeros(6), 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        if c.dist <= 0.0 and c.efc_address >= 0 and np.isin(c.geom, robot).any():
            mujoco.mj_contactForce(env.mj_model, d, i, force)
            total += float(force[0])
    return total


class MopaEnv(gymnasium.Env):
    """One MoPA task as a Gymnasium env on the CPU MuJoCo twin (direct actions; see the module docstring).

    Args:
      task: registry name ("push2d", ...) or Gymnasium id.
      render_mode: None or "rgb_array" (offscreen EGL/OSMesa, `mopa_jax.envs.render.FrameRenderer`).
      width / height / camera: render settings (camera default: the task's).
      direct_scale_by_omega: MoPA's direct step f(u) (True) or the SAC baseline's dq_step * u (False).
      **overrides: task preset fields / task options, as for `mopa_jax.envs.make`.

    Attributes:
      task: the `Env` (models, preset, planner spec).
      mode: the action mode (`action_modes.MopaJoint` or `DirectJoint`) that maps actions to targets.
      data: the CPU `mujoco.MjData` of the running episode.
      ghost: (dof,) robot joints drawn as a translucent ghost by `render` (set by `MotionPlannerWrapper`), or None.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "push2d", render_mode: str | None = None, width: int = 480, height: int = 360,
                 camera: str | None = None, direct_scale_by_omega: bool = True, **overrides: Any):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: None, 'rgb_array'")
        self.task = _task(_task_name(task), tuple(sorted(overrides.items())))
        self.render_mode = render_mode
        self.direct_scale_by_omega = direct_scale_by_omega
        self._width, self._height, self._camera = width, height, camera
        env = self.task
        self.mode = joint_mode(env, direct_scale_by_omega)
        self.observation_space = spaces.Box(-np.inf, np.inf, (env.obs_size,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
        self._init, self._route = _cpu_functions(env, self.mode)
        self.data = mujoco.MjData(env.mj_model)
        self.ghost: np.ndarray | None = None
        self._ctrl_state = np.zeros(env.dof)
        self._steps = 0
        self._obs = np.zeros(env.obs_size, np.float32)
        self._terms: dict[str, float] = {}
        self._renderer = None
        self.metadata = dict(self.metadata, render_fps=max(1, round(1.0 / env.control_dt)))

    # ---- Gymnasium API -----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        env, d = self.task, self.data
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2 ** 31 - 1)))
        qpos, qvel = jax.device_get(self._init(key))
        mujoco.mj_resetData(env.mj_model, d)
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(env.mj_model, d)  # as `Env.reset`: the first substep's bias force is the reset state's
        self._ctrl_state = np.zeros(env.dof)
        self._steps = 0
        self.ghost = None
        obs, _, _, terms = self._evaluate()
        self._obs = obs
        self._terms = {k: 0.0 for k in terms}
        return obs.copy(), {"success": False, "is_success": False}

    def step(self, action):
        q = self.data.qpos[self.task.robot_qpos_ids]
        routing = jax.device_get(self._route(q, np.asarray(action, np.float32)))
        return self.step_target(np.concatenate([routing.target, routing.gripper]))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from mopa_jax.envs.render import FrameRenderer

            self._renderer = FrameRenderer(self.task, self._width, self._height, self._camera)
        return self._renderer.render(self.data.qpos, ghost=self.ghost)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---- lower level -------------------------------------------------------------------------------
    def step_target(self, target: np.ndarray, q_ref: np.ndarray | None = None):
        """One env step towards the absolute `target` (action_size,): robot joints, then raw gripper entries;
        `q_ref` (dof,) the controller's reference (default: the measured joints; see `Env.step`)."""
        env, d = self.task, self.data
        warnings_before = d.warning[_BADQACC].number
        self._ctrl_state = env.twin_step(d, np.asarray(target, np.float64), self._ctrl_state, q_ref)
        force = cpu_contact_force(env, d)
        self._steps += 1
        unstable = (d.warning[_BADQACC].number > warnings_before
                    or not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()))
        obs, reward, success, terms = self._evaluate()
        if unstable:  # as `Env.step`: end the episode and keep finite numbers
            obs, reward, success, force = self._obs, 0.0, False, 0.0
            terms = {k: 0.0 for k in terms}
        self._obs, self._terms = obs, terms
        truncated = bool(unstable or (self._steps >= env.horizon and not success))
        info = {"success": success, "is_success": success, "contact_force": force, "unstable": bool(unstable),
                **terms}
        return obs.copy(), reward, success, truncated, info

    @property
    def reward_terms(self) -> dict[str, float]:
        """Named reward components after the last step (the "grasped" flag of Sawyer Lift among them)."""
        return dict(self._terms)

    def _evaluate(self) -> tuple[np.ndarray, float, bool, dict[str, float]]:
        # The task's own JAX observation and reward on the CPU state (`twin`: tests check the copied fields
        # give the same numbers as a full `mjx.put_data`).
        obs, reward, success, terms = jax.device_get(twin_observe_reward(self.task, self.data))
        return (np.asarray(obs, np.float32), float(reward), bool(success),
                {k: float(v) for k, v in terms.items()})


class MotionPlannerWrapper(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """MoPA's action routing for a `MopaEnv`: large actions become motion-planner paths (module docstring).

    Args:
      env: a `MopaEnv` (possibly wrapped by `gymnasium.make`'s checkers).
      algorithm: planner algorithm ("rrt_connect" or "rrt_star").
      max_path_len: longest path in waypoints (None: any); a longer plan fails, as in the trainer (never cut).
      gamma: discount of `info["option_return"]`.
      planner: a ready `MotionPlanner` (default: one built from the task's planner spec).
    Planner seeds are drawn from the env's `np_random`, so `reset(seed=...)` makes episodes reproducible
    (as long as every OMPL solve finishes within its time limit).
    """

    def __init__(self, env: gymnasium.Env, algorithm: str = "rrt_connect", max_path_len: int | None = None,
                 gamma: float = 0.99, planner=None):
        gymnasium.utils.RecordConstructorArgs.__init__(self, algorithm=algorithm, max_path_len=max_path_len,
                                                       gamma=gamma)
        gymnasium.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, MopaEnv):
            raise TypeError(f"MotionPlannerWrapper needs a MopaEnv, got {type(base).__name__}")
        if planner is None:
            from mopa_jax.planner import MotionPlanner

            planner = MotionPlanner(base.task.planner_spec(), algorithm=algorithm,
                                    time_limit=base.task.preset.planner.time_limit)
        self.planner = planner
        self.max_path_len = max_path_len
        self.gamma = gamma

    def step(self, action):
        base: MopaEnv = self.env.unwrapped
        u = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        task, d = base.task, base.data
        q = d.qpos[task.robot_qpos_ids].copy()
        routing = jax.device_get(base._route(q, u))  # the trainer's routing (`ActionMode.route`), float32
        if not bool(routing.planner):
            obs, reward, terminated, truncated, info = self.env.step(u)
            return obs, reward, terminated, truncated, {**info, "planner": False, "option_steps": 1,
                                                        "option_return": reward}
        goal = np.asarray(routing.goal, np.float64)
        attach = base.reward_terms.get("grasped", 0.0) > 0.5
        seed = int(base.np_random.integers(1, 2 ** 31 - 1))
        result = self.planner.plan(d.qpos.copy(), goal, attach=attach, seed=seed)
        status = str(getattr(result.status, "value", result.status))
        # The trainer's rule (`planner.path.fit_path`), never cutting: a longer plan fails.
        path, too_long, failed = fit_path(np.asarray(result.path), self.max_path_len, cut=False)
        if too_long:
            status = "too_long"
        gripper = np.asarray(routing.gripper)
        if failed:  # hold the joints and the fingers (gripper command 0) for one step
            gripper = np.zeros_like(gripper)
        base.ghost = path[-1].copy()
        follow = _plan_follow(task)
        total, discounted = 0.0, 0.0
        q_des = q.astype(np.float32)
        try:
            for k, waypoint in enumerate(path[1:].astype(np.float32)):
                q_ref = q_des  # the collector's plan following: the previous desired joints carry over
                q_des = np.asarray(follow(d.qpos[task.robot_qpos_ids].astype(np.float32), waypoint, q_ref))
                obs, reward, terminated, truncated, info = base.step_target(np.concatenate([q_des, gripper]),
                                                                            q_ref=q_ref)
                total += reward
                discounted += self.gamma ** k * reward
                if terminated or truncated:
                    break
        finally:
            base.ghost = None
        return obs, total, terminated, truncated, {**info, "planner": True, "plan_status": status,
                                                   "plan_goal": np.asarray(result.goal), "option_steps": k + 1,
                                                   "option_return": discounted}


class MopaVectorEnv(VectorEnv):
    """`num_envs` copies of a task on batched MJX under `jax.jit`, direct actions, same-step auto-reset.

    Args:
      task: registry name or Gymnasium id.
      num_envs: batch size (every distinct size compiles the MJX step again).
      direct_scale_by_omega: as for `MopaEnv`.
      **overrides: task preset fields / task options.
    `step` returns numpy arrays: obs (num_envs, obs_size) (the new episode's where one ended), reward,
    terminated (success), truncated (horizon / instability), and info with "success", "contact_force",
    and "final_obs" / "_final_obs" for the envs that ended.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, task: str = "push2d", num_envs: int = 4, direct_scale_by_omega: bool = True,
                 **overrides: Any):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.task = _task(_task_name(task), tuple(sorted(overrides.items())))
        env = self.task
        self.num_envs = num_envs
        self.direct_scale_by_omega = direct_scale_by_omega
        self.mode = joint_mode(env, direct_scale_by_omega)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (env.obs_size,), np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._reset_fn, self._step_fn = _batch_functions(env, num_envs, self.mode)
        self.state: EnvState | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2 ** 31 - 1)))
        self.state = self._reset_fn(key)
        return np.asarray(self.state.obs), {}

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        self.state = self._step_fn(self.state, jnp.asarray(actions, jnp.float32))
        s = jax.device_get((self.state.obs, self.state.final_obs, self.state.reward, self.state.done,
                            self.state.truncated, self.state.success, self.state.contact_force))
        obs, final_obs, reward, done, truncated, success, force = (np.asarray(x) for x in s)
        info: dict[str, Any] = {"success": success, "contact_force": force}
        if done.any():
            final = np.empty(self.num_envs, dtype=object)
            for i in np.flatnonzero(done):
                final[i] = final_obs[i]
            info["final_obs"], info["_final_obs"] = final, done.copy()
        return obs, reward, done & ~truncated, truncated, info


@functools.cache
def _batch_functions(env: Env, num_envs: int, mode: ActionMode):
    """Jitted (reset(key) -> batched EnvState, step(state, u) -> EnvState) for a batch of `num_envs`."""
    def targets(state, u):
        return direct_targets(env, mode, state.mjx_data.qpos[:, env.robot_qpos_ids], u)

    # The physics is the trainer's compiled step (one program per task and batch size, see `compile_step_envs`).
    mesh = make_mesh(1)
    split = split_leading(mesh)
    physics, targets_fn = compile_step_envs(env, mesh), jax.jit(targets, out_shardings=split)
    stepping = jax.device_put(jnp.ones(num_envs, bool), split)

    def step(state, u):
        q = state.mjx_data.qpos[:, env.robot_qpos_ids]  # a direct step's controller reference
        return physics(state, targets_fn(state, u), stepping, q)[0]

    batch_reset_fn = compile_reset(env, mesh)

    def reset(key):  # = batch_reset(env, key, num_envs)
        return batch_reset_fn(jax.random.split(key, num_envs))

    return reset, step


def make_gym(name: str, use_planner: bool = False, render_mode: str | None = None,
             planner_kwargs: dict | None = None, **kwargs: Any) -> gymnasium.Env:
    """A Gymnasium env of task `name` (registry name or Gymnasium id) on the CPU twin.

    Args:
      name: "push2d", "reach2d", "sawyer_push", "sawyer_lift", "sawyer_assembly" or their `GYM_IDS`.
      use_planner: wrap it in `MotionPlannerWrapper` (MoPA's routing of large actions to the planner).
      render_mode: None or "rgb_array".
      planner_kwargs: arguments of `MotionPlannerWrapper`.
      **kwargs: `MopaEnv` arguments (preset overrides, render size, ...).
    Returns:
      `gymnasium.make(id, ...)`, wrapped for the planner if asked.
    """
    env = gymnasium.make(GYM_IDS[_task_name(name)], render_mode=render_mode, **kwargs)
    return MotionPlannerWrapper(env, **(planner_kwargs or {})) if use_planner else env


def make_gym_vec(name: str, num_envs: int, **kwargs: Any) -> MopaVectorEnv:
    """A `MopaVectorEnv` of task `name` with `num_envs` MJX envs (see the class)."""
    return MopaVectorEnv(_task_name(name), num_envs, **kwargs)


def register_envs() -> None:
    """Register the four tasks with Gymnasium (done on import; idempotent)."""
    for task, gym_id in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(id=gym_id, entry_point=f"{__name__}:MopaEnv", kwargs={"task": task},
                               vector_entry_point=f"{__name__}:MopaVectorEnv")


register_envs()

__all__ = ["GYM_IDS", "MopaEnv", "MopaVectorEnv", "MotionPlannerWrapper", "direct_targets", "joint_mode",
           "make_gym", "make_gym_vec", "register_envs"]

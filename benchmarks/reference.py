"""The original MoPA-RL design rebuilt from our own parts, to measure our speed-up as a ratio.

One CPU MuJoCo env (the task's CPU twin with the task's controller), the motion planner called
in-process and waited for, one SAC update per policy decision (jitted, on the default JAX device),
no batching — the structure of the original PyTorch + mujoco-py trainer (clvrai/mopa-rl, `rl/trainer.py` and
`rl/mopa_rollouts.py`). Run on
the same machine in the same call as `benchmarks.train_throughput`, the ratio of the two is the
speed-up of our design.

What it leaves out, in the reference's favour: observations and rewards are not computed (the
original computed them in NumPy, cheap next to 75-100 physics substeps), and transitions are not
stored (updates sample a pre-filled replay). So the measured ratio is a lower bound.

`python -m benchmarks.reference [--task push2d] [--seconds 30]`
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import mujoco
import numpy as np

from mopa_jax import envs
from mopa_jax.action_space import ActionSpace, direct_joint_delta, needs_planner, rescale_action
from mopa_jax.agents import sac as sac_lib


def cpu_controller(env):
    """A function `(d, target) -> None` running one env step of `env`'s controller on CPU MjData `d` (`Env.twin_step`;
    `target` (dof,): the gripper entries are 0)."""
    ctrl_state = np.zeros(env.dof)

    def step(d, target):
        nonlocal ctrl_state
        ctrl_state = env.twin_step(d, np.concatenate([target, np.zeros(env.gripper_dim)]), ctrl_state)
    return step


def run(task: str = "push2d", seconds: float = 30.0, seed: int = 0) -> dict:
    """Env steps/s and decisions/s of the unbatched original design over `seconds` after a warm-up."""
    from mopa_jax.planner import MotionPlanner

    env = envs.make(task)
    spec = env.planner_spec()
    planner = MotionPlanner(spec, seed=seed)
    space = ActionSpace(env.dof, env.gripper_dim, env.dq_step, env.preset.dq_mp, env.preset.omega)
    config = sac_lib.SACConfig()
    key = jax.random.PRNGKey(seed)
    sac_state = sac_lib.init_sac_state(key, config, env.obs_size, env.action_size)
    from benchmarks.sac_update import _filled_replay

    replay = _filled_replay(env.obs_size, env.action_size, 10_000, key)
    update = jax.jit(functools.partial(sac_lib.sac_update_many, config=config, num_updates=1))
    networks = sac_lib.make_networks(config, env.obs_size, env.action_size)
    act = jax.jit(networks.sample_action)
    step = cpu_controller(env)
    d = mujoco.MjData(env.mj_model)
    init = np.asarray(jax.device_get(env.reset(key).mjx_data.qpos), np.float64)
    d.qpos[:] = init
    mujoco.mj_forward(env.mj_model, d)
    obs = np.zeros((env.obs_size,), np.float32)
    ids = np.asarray(env.robot_qpos_ids)
    lo, hi = env.joint_limits[:, 0], env.joint_limits[:, 1]
    rng = np.random.default_rng(seed)

    def decision(k):
        nonlocal sac_state
        # The untrained policy's actions are near 0 (direct); draw u uniformly, as the warm-up does, so
        # the planner share is realistic, but still pay for the policy forward pass.
        jax.block_until_ready(act(sac_state.policy_params, obs, k))
        u = rng.uniform(-1, 1, env.action_size).astype(np.float32)
        q = d.qpos[ids].copy()
        if bool(needs_planner(u, space)):
            goal = np.clip(q + np.asarray(rescale_action(u, space))[: env.dof], lo, hi)
            result = planner.plan(d.qpos.copy(), goal)
            waypoints = result.path[1:] if len(result.path) > 1 else result.path[:1]
        else:
            waypoints = [np.clip(q + np.asarray(direct_joint_delta(u, space)), lo, hi)]
        for w in waypoints:
            step(d, w)
        sac_state, metrics = update(sac_state, replay, k)
        jax.block_until_ready(metrics)
        if (d.qpos[ids] <= lo + 1e-3).any() or (d.qpos[ids] >= hi - 1e-3).any() or rng.random() < 0.01:
            d.qpos[:] = init  # keep the arm in the task's workspace, like episode resets would
            d.qvel[:] = 0
            mujoco.mj_forward(env.mj_model, d)
        return len(waypoints)

    for i in range(3):  # warm-up: jit compiles
        decision(jax.random.fold_in(key, i))
    steps = decisions = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += decision(jax.random.fold_in(key, 1000 + decisions))
        decisions += 1
    dt = time.perf_counter() - t0
    return {"task": task, "env_steps_per_s": steps / dt, "decisions_per_s": decisions / dt,
            "updates_per_s": decisions / dt, "seconds": dt, "device": str(jax.devices()[0])}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push2d")
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args(argv)
    print(" ".join(f"{k}={v}" for k, v in run(args.task, args.seconds).items()))


if __name__ == "__main__":
    main()

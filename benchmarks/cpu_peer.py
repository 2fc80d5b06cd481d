"""The CPU peer of the batched MJX env: plain CPU MuJoCo, one process per core, same MJCF, same env step.

`python -m benchmarks.cpu_peer [--tasks ...] [--physics lean full] [--procs N] [--seconds S]` starts N
processes (default: every core), each stepping one env of the task on CPU MuJoCo (`mujoco.MjData`) with the
task's own controller and substeps (`Env.twin_step`: `sawyer.cpu_step` / `push2d.cpu_step`, the same control
step as the MJX `batch_step`) under random direct actions q + dq_step u, resetting at the horizon, and prints the summed env
steps/s. `--physics` picks the model(s) simulated ("lean": what `make(name)` simulates; "full": the
planner's full model, the original design's choice; or `LeanPhysics` overrides as in env_throughput).
`run()` returns the figures with each model's MJX contact budget for `benchmarks.run`. The processes keep JAX (which
`make` imports) on the CPU, off a GPU's memory (`mopa_jax.cpu_children`).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import numpy as np

from benchmarks.env_throughput import parse_physics, physics_label
from mopa_jax.cpu_children import cpu_only_children


def _worker(args: tuple) -> tuple[float, int, str]:
    """(env steps/s, steps, the platforms JAX may use in this process: `jax.config.jax_platforms`, "None" for any)
    of one process stepping task `name` for `seconds` after a short warm-up."""
    name, physics, seconds, seed = args
    import jax
    import mujoco

    from mopa_jax.envs import make

    env = make(name, physics=physics)
    ctrl_state = np.zeros(env.dof)

    def step(d, target):  # the task's own CPU control step (`Env.twin_step`)
        nonlocal ctrl_state
        ctrl_state = env.twin_step(d, target, ctrl_state)

    rng = np.random.default_rng(seed)
    d = mujoco.MjData(env.mj_model)

    def reset():
        mujoco.mj_resetData(env.mj_model, d)
        d.qpos[:] = env.mj_model.qpos0
        if hasattr(env, "init_arm_qpos"):
            d.qpos[env.robot_qpos_ids] = env.init_arm_qpos
        mujoco.mj_kinematics(env.mj_model, d)

    def run_for(limit: float) -> tuple[float, int]:
        reset()
        n, t0, t = 0, time.perf_counter(), 0
        while time.perf_counter() - t0 < limit:
            u = rng.uniform(-1.0, 1.0, env.action_size)
            step(d, np.concatenate([d.qpos[env.robot_qpos_ids] + env.dq_step * u[: env.dof], u[env.dof:]]))
            n, t = n + 1, t + 1
            if t >= env.horizon or not np.isfinite(d.qpos).all():
                reset()
                t = 0
        return n / (time.perf_counter() - t0), n

    run_for(min(1.0, seconds / 4))
    return (*run_for(seconds), str(jax.config.jax_platforms))


def measure(name: str, physics="lean", procs: int | None = None, seconds: float = 5.0) -> dict:
    """Summed env steps/s of `procs` CPU MuJoCo processes (default: all cores) on task `name`, and the JAX platforms
    the processes were allowed (["cpu"]: `make` imports JAX, which must stay off a GPU's memory, `cpu_only_children`)."""
    procs = procs or os.cpu_count() or 1
    with cpu_only_children():
        pool = mp.get_context("spawn").Pool(procs)
    with pool:
        out = pool.map(_worker, [(name, physics, seconds, i) for i in range(procs)])
    rates = [r for r, _, _ in out]
    return {"env_steps_per_s": float(np.sum(rates)), "per_process": float(np.mean(rates)), "procs": procs,
            "seconds": seconds, "steps": int(sum(n for _, n, _ in out)),
            "jax_platforms": sorted({p for _, _, p in out})}


def run(tasks: list[str], physics: list | None = None, procs: int | None = None, seconds: float = 5.0) -> dict:
    """{task: {physics label: measure(...) + the model's contact budget and substeps}}."""
    from mopa_jax.envs import make
    from mopa_jax.envs.lean import contact_budget

    out = {"procs": procs or os.cpu_count(), "cpu_count": os.cpu_count(), "tasks": {}}
    for name in tasks:
        out["tasks"][name] = {}
        for ph in physics or ["lean", "full"]:
            env = make(name, physics=ph)
            r = measure(name, ph, procs=procs, seconds=seconds)
            r.update(budget=contact_budget(env.mj_model), n_substeps=env.n_substeps,
                     timestep=float(env.mj_model.opt.timestep))
            out["tasks"][name][physics_label(ph)] = r
            print(f"cpu peer {name:<16} {physics_label(ph):<28} {r['env_steps_per_s']:>10.0f} env steps/s "
                  f"({r['procs']} procs, {r['per_process']:.0f} each)", flush=True)
    return out


def main() -> None:
    from mopa_jax.envs import TASK_NAMES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=list(TASK_NAMES))
    parser.add_argument("--physics", nargs="+", default=["lean", "full"], help="lean, full or k=v,k=v overrides")
    parser.add_argument("--procs", type=int, default=None, help="processes (default: every core)")
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    run(args.tasks, [parse_physics(p) for p in args.physics], procs=args.procs, seconds=args.seconds)


if __name__ == "__main__":
    main()

"""Batched env throughput: auto-resetting env steps/s per task and batch size, compile time apart.

`python -m benchmarks.env_throughput [--tasks ...] [--batch-sizes 1 8 64] [--steps N] [--repeats R]` runs,
on whatever device JAX sees, one jitted `mopa_jax.envs.batch_step` (vmapped, with auto-reset) per task
and batch size on random direct actions (|dq| <= dq_step), and prints env steps/s (= batch x calls / s,
median over repeats) with the first call's compile time. `run()` returns the same numbers as a dict for
`benchmarks.run`.

On CPU, `import mopa_jax` (first, before JAX initialises) adds `--xla_cpu_use_fusion_emitters=false` to
XLA_FLAGS (see `mopa_jax/__init__.py`); the flags in use are printed and returned.
"""

from __future__ import annotations

import argparse
import os
import time

import mopa_jax  # noqa: F401  (first: sets the XLA:CPU flag before JAX initialises)
import jax
import jax.numpy as jnp
import numpy as np

from mopa_jax.envs import TASK_NAMES, batch_step, make


def _direct_targets(env, state, key: jax.Array) -> jax.Array:
    q = state.mjx_data.qpos[:, env.robot_qpos_ids]
    u = jax.random.uniform(key, (q.shape[0], env.action_size), minval=-1.0, maxval=1.0)
    return jnp.concatenate([q + env.dq_step * u[:, : env.dof], u[:, env.dof:]], axis=1)


def measure(name: str, batch_size: int, steps: int = 20, repeats: int = 3, seed: int = 0) -> dict:
    """Env steps/s of task `name` at `batch_size` (each call = one env step of every env)."""
    env = make(name)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(lambda s, k: batch_step(env, s, _direct_targets(env, s, k)))
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    state = reset(jax.random.split(key, batch_size))
    jax.block_until_ready(state.obs)
    reset_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    state = step(state, key)
    jax.block_until_ready(state.obs)
    step_compile = time.perf_counter() - t0
    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        for i in range(steps):
            state = step(state, jax.random.fold_in(key, r * steps + i))
        jax.block_until_ready(state.obs)
        rates.append(batch_size * steps / (time.perf_counter() - t0))
    return {"env_steps_per_s": float(np.median(rates)), "min": float(np.min(rates)), "max": float(np.max(rates)),
            "reset_compile_s": reset_compile, "step_compile_s": step_compile, "steps_per_call": batch_size,
            "substeps_per_step": env.n_substeps, "physics_steps_per_s": float(np.median(rates)) * env.n_substeps}


def run(tasks: list[str] | None = None, batch_sizes: list[int] | None = None, steps: int = 20,
        repeats: int = 3) -> dict:
    """{task: {batch_size: measure(...)}} plus the device description."""
    tasks = list(tasks or TASK_NAMES)
    batch_sizes = list(batch_sizes or [1, 8, 64])
    out = {"device": str(jax.devices()[0]), "xla_flags": os.environ.get("XLA_FLAGS", ""), "steps": steps,
           "repeats": repeats, "tasks": {}}
    for name in tasks:
        out["tasks"][name] = {str(b): measure(name, b, steps=steps, repeats=repeats) for b in batch_sizes}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=list(TASK_NAMES))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 8, 64])
    parser.add_argument("--steps", type=int, default=20, help="timed calls per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"device: {jax.devices()[0]}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"{'task':<16} {'batch':>6} {'env steps/s':>12} {'(min-max)':>18} {'compile s':>10}")
    for name in args.tasks:
        for b in args.batch_sizes:
            r = measure(name, b, steps=args.steps, repeats=args.repeats)
            print(f"{name:<16} {b:>6} {r['env_steps_per_s']:>12.1f} {r['min']:>8.1f}-{r['max']:<9.1f} "
                  f"{r['reset_compile_s'] + r['step_compile_s']:>10.1f}", flush=True)


if __name__ == "__main__":
    main()

"""Batched env throughput: auto-resetting env steps/s per task, model variant and batch size, compile apart.

`python -m benchmarks.env_throughput [--tasks ...] [--batch-sizes 1 8 64] [--physics lean ...] [--steps N]
[--repeats R]` runs, on whatever device JAX sees, the trainer's compiled physics step
(`mopa_jax.rollout.compile_step_envs`: the vmapped env step with the controller, substeps and auto-reset)
per task, physics variant and batch size on random direct actions (|dq| <= dq_step), and prints
env steps/s (= batch x calls / s, median over repeats) with the first call's compile time and the fraction
of env steps whose contact budget overflowed (`EnvState.contact_overflow`). `--physics` takes "lean" (the
default model), "full" (the planner's full model) or `LeanPhysics` overrides of the lean model written
`k=v,k=v` (e.g. `timestep=0.005,max_contact_points=8`), so one call can sweep variants. `run()` returns the
same numbers, with each model's contact budget (`mopa_jax.envs.lean.contact_budget`), for `benchmarks.run`.

On CPU, `import mopa_jax` (first, before JAX initialises) adds `--xla_cpu_use_fusion_emitters=false` to
XLA_FLAGS (see `mopa_jax/__init__.py`); the flags in use are printed and returned.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import mopa_jax  # noqa: F401  (first: sets the XLA:CPU flag before JAX initialises)
import jax
import jax.numpy as jnp
import numpy as np

from mopa_jax.envs import TASK_NAMES, make


def _direct_targets(env, state, key: jax.Array) -> jax.Array:
    q = state.mjx_data.qpos[:, env.robot_qpos_ids]
    u = jax.random.uniform(key, (q.shape[0], env.action_size), minval=-1.0, maxval=1.0)
    return jnp.concatenate([q + env.dq_step * u[:, : env.dof], u[:, env.dof:]], axis=1)


def parse_physics(text: str):
    """A `--physics` word: "lean", "full" or `k=v,k=v` LeanPhysics overrides (a dict)."""
    if text in ("lean", "full"):
        return text
    from mopa_jax.envs.lean import LeanPhysics

    types = {f.name: f.type for f in dataclasses.fields(LeanPhysics)}
    out = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        if key not in types:
            raise ValueError(f"--physics {text!r}: unknown field {key!r}; valid: {sorted(types)}")
        out[key] = value if types[key] in (str, "str") else (int(value) if types[key] in (int, "int") else float(value))
    return out


def physics_label(physics) -> str:
    """The JSON key of a physics variant ("lean", "full" or "k=v,k=v")."""
    return physics if isinstance(physics, str) else ",".join(f"{k}={v}" for k, v in physics.items())


def measure(name: str, batch_size: int, steps: int = 20, repeats: int = 3, seed: int = 0, physics="lean",
            overrides: dict | None = None) -> dict:
    """Env steps/s of task `name` at `batch_size` (each call = one env step of every env).

    The step is the trainer's own compiled physics step (`mopa_jax.rollout.compile_step_envs`: controller,
    substeps and auto-reset), fed random direct targets by a small jitted function; two warm-up calls come
    before the timing (a second call can compile again); `reset_compile_s` is the first reset, which compiles
    that step (the reset runs through it, `rollout.compile_reset`), `step_compile_s` the two warm-up steps after
    it. `overrides`: task preset fields. With the default
    model and no overrides the env is the trainer's own (`envs.make` returns one object per configuration),
    so `--quick` times the program the test suite has compiled and traced already.
    """
    from mopa_jax import parallel
    from mopa_jax.envs.lean import contact_budget
    from mopa_jax.rollout import compile_reset, compile_step_envs

    env = make(name, physics=physics, **(overrides or {}))
    mesh = parallel.make_mesh(1)
    split = parallel.split_leading(mesh)
    reset = compile_reset(env, mesh)
    physics_step = compile_step_envs(env, mesh)
    stepping = jax.device_put(jnp.ones((batch_size,), bool), split)

    @jax.jit
    def targets(state, key):
        return _direct_targets(env, state, key), state.mjx_data.qpos[:, env.robot_qpos_ids]

    @jax.jit
    def count(total, state):
        return total + jnp.sum(state.contact_overflow)

    def step(state, key, overflows):
        target, q_ref = targets(state, key)
        state = physics_step(state, target, stepping, q_ref)[0]
        return state, count(overflows, state)

    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    state = reset(jax.random.split(key, batch_size))
    jax.block_until_ready(state.obs)
    reset_compile = time.perf_counter() - t0
    overflows = jnp.zeros((), jnp.int32)
    t0 = time.perf_counter()
    for i in range(2):
        state, overflows = step(state, jax.random.fold_in(key, 10_000 + i), overflows)
    jax.block_until_ready(state.obs)
    step_compile = time.perf_counter() - t0
    rates = []
    for r in range(repeats):
        t0 = time.perf_counter()
        for i in range(steps):
            state, overflows = step(state, jax.random.fold_in(key, r * steps + i), overflows)
        jax.block_until_ready(state.obs)
        rates.append(batch_size * steps / (time.perf_counter() - t0))
    total = batch_size * (repeats * steps + 2)
    return {"env_steps_per_s": float(np.median(rates)), "min": float(np.min(rates)), "max": float(np.max(rates)),
            "reset_compile_s": reset_compile, "step_compile_s": step_compile, "steps_per_call": batch_size,
            "substeps_per_step": env.n_substeps, "physics_steps_per_s": float(np.median(rates)) * env.n_substeps,
            "overflow_fraction": float(overflows) / total, "finite": bool(np.isfinite(np.asarray(state.obs)).all()),
            "budget": contact_budget(env.mj_model)}


def run(tasks: list[str] | None = None, batch_sizes: list[int] | None = None, steps: int = 20,
        repeats: int = 3, physics: list | None = None, on_result=None, overrides: dict | None = None) -> dict:
    """{"tasks": {task: {batch_size: measure(...)}}} for the lean model, plus {"variants": {task: {label:
    {batch_size: ...}}}} for every other `physics` entry, and the device description. `on_result(out)` is
    called after each measurement (to save partial results)."""
    tasks = list(tasks or TASK_NAMES)
    batch_sizes = list(batch_sizes or [1, 8, 64])
    physics = list(physics or ["lean"])
    out = {"device": str(jax.devices()[0]), "xla_flags": os.environ.get("XLA_FLAGS", ""), "steps": steps,
           "repeats": repeats, "tasks": {}, "variants": {}}
    for ph in physics:
        for name in tasks:
            for b in batch_sizes:
                r = measure(name, b, steps=steps, repeats=repeats, physics=ph, overrides=overrides)
                if ph == "lean":
                    out["tasks"].setdefault(name, {})[str(b)] = r
                else:
                    out["variants"].setdefault(name, {}).setdefault(physics_label(ph), {})[str(b)] = r
                print(f"env_step {name:<16} {physics_label(ph):<28} batch {b:>6}: {r['env_steps_per_s']:>10.0f} "
                      f"env steps/s, compile {r['reset_compile_s'] + r['step_compile_s']:.0f} s, overflow "
                      f"{r['overflow_fraction']:.4f}", flush=True)
                if on_result is not None:
                    on_result(out)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=list(TASK_NAMES))
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 8, 64])
    parser.add_argument("--steps", type=int, default=20, help="timed calls per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--physics", nargs="+", default=["lean"], help="lean, full or k=v,k=v LeanPhysics overrides")
    args = parser.parse_args()
    print(f"device: {jax.devices()[0]}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
    run(args.tasks, args.batch_sizes, steps=args.steps, repeats=args.repeats,
        physics=[parse_physics(p) for p in args.physics])


if __name__ == "__main__":
    main()

"""SAC update throughput: one jitted update per call vs `lax.scan` of K updates, at batch 256.

`python -m benchmarks.sac_update [--task sawyer_assembly] [--quick]` prints updates/s for both and
returns them from `run()` for `benchmarks.run`. Shapes come from the task's obs/action sizes.
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from mopa_jax import replay as replay_lib
from mopa_jax.agents import sac as sac_lib

# (obs_size, action_size) per task, as in mopa_jax.envs (kept here so the benchmark needs no MJX model).
TASK_SHAPES = {"push2d": (20, 4), "sawyer_push": (40, 7), "sawyer_lift": (35, 8), "sawyer_assembly": (38, 7)}


def _filled_replay(obs_size: int, action_size: int, capacity: int, key: jax.Array) -> replay_lib.ReplayState:
    buffer = replay_lib.ReplayBuffer(capacity=capacity, obs_size=obs_size, action_size=action_size)
    k1, k2, k3 = jax.random.split(key, 3)
    data = replay_lib.Transition(
        obs=jax.random.normal(k1, (capacity, obs_size)),
        action=jax.random.uniform(k2, (capacity, action_size), minval=-1, maxval=1),
        reward=jax.random.normal(k3, (capacity,)), next_obs=jax.random.normal(k1, (capacity, obs_size)),
        done=jnp.zeros((capacity,)), steps=jnp.ones((capacity,)))
    return replay_lib.insert(replay_lib.init(buffer), data)


def run(task: str = "sawyer_assembly", scan_length: int = 64, repeats: int = 5, calls: int = 20,
        batch_size: int = 256) -> dict:
    """Updates/s of a single jitted update and of a `lax.scan` of `scan_length` updates (median over repeats)."""
    obs_size, action_size = TASK_SHAPES[task]
    config = sac_lib.SACConfig(batch_size=batch_size)
    key = jax.random.PRNGKey(0)
    state = sac_lib.init_sac_state(key, config, obs_size, action_size)
    replay = _filled_replay(obs_size, action_size, 10_000, key)
    results = {}
    for name, k in (("single", 1), ("scan", scan_length)):
        fn = jax.jit(functools.partial(sac_lib.sac_update_many, config=config, num_updates=k))
        t0 = time.perf_counter()
        state, m = fn(state, replay, key)
        jax.block_until_ready(m)
        compile_s = time.perf_counter() - t0
        rates = []
        for r in range(repeats):
            t0 = time.perf_counter()
            for i in range(calls):
                state, m = fn(state, replay, jax.random.fold_in(key, r * calls + i))
            jax.block_until_ready(m)
            rates.append(calls * k / (time.perf_counter() - t0))
        results[name] = {"updates_per_s": float(np.median(rates)), "min": float(np.min(rates)),
                         "max": float(np.max(rates)), "compile_s": compile_s, "updates_per_call": k}
    return {"task": task, "batch_size": batch_size, "device": str(jax.devices()[0]), **results}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="sawyer_assembly", choices=sorted(TASK_SHAPES))
    parser.add_argument("--scan-length", type=int, default=64)
    parser.add_argument("--quick", action="store_true", help="few repeats (for tests)")
    args = parser.parse_args(argv)
    res = run(args.task, args.scan_length, repeats=2 if args.quick else 5, calls=2 if args.quick else 20)
    print(f"sac_update on {res['device']} ({args.task} shapes, batch {res['batch_size']}):")
    for name in ("single", "scan"):
        r = res[name]
        print(f"  {name:6s} x{r['updates_per_call']:<3d} {r['updates_per_s']:10.0f} updates/s "
              f"(min {r['min']:.0f}, max {r['max']:.0f}; compile {r['compile_s']:.1f} s)")


if __name__ == "__main__":
    main()

"""CI smoke check on a second interpreter (where pip resolves the newest jax): import, then one jitted env step.

`python .ci/newest_jax_smoke.py` builds push2d, resets a batch of 2 and takes one auto-resetting batch step
under `jax.jit`, and fails unless the step moved the arm towards its target and every float is finite.
"""

import os
import sys
import time

import mopa_jax  # noqa: F401  (first: the package's XLA flags before JAX initialises)
import jax
import jax.numpy as jnp
import numpy as np

from mopa_jax.envs import batch_reset, batch_step, make

t0 = time.perf_counter()
env = make("push2d")
state = jax.jit(lambda key: batch_reset(env, key, 2))(jax.random.PRNGKey(0))
q0 = state.mjx_data.qpos[:, env.robot_qpos_ids]
targets = q0 + 0.05
after = jax.jit(lambda s, t: batch_step(env, s, t))(state, targets)
q1 = np.asarray(after.mjx_data.qpos[:, env.robot_qpos_ids])
finite = all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(after) if jnp.issubdtype(x.dtype, jnp.floating))
moved = np.all((q1 - np.asarray(q0)) > 0.01)
print(f"python {sys.version.split()[0]} jax {jax.__version__} XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}: "
      f"push2d batch step in {time.perf_counter() - t0:.0f} s, "
      f"joint change {np.round(q1 - np.asarray(q0), 3).tolist()}")
if not (finite and moved):
    sys.exit("newest-jax smoke check failed: " + ("non-finite state" if not finite else "the arm did not move"))
print("newest-jax smoke check passed")

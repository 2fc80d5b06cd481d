"""The env's own observation and reward (JAX code) evaluated on a CPU MuJoCo state (the CPU twin).

`twin_observe_reward(env, d)` copies the fields the observation and reward read (positions, orientations,
velocities and the contact list) out of an `mujoco.MjData` into fixed-shape float32 arrays and runs one
jitted function of `env._observe` / `env._reward` on them. The contact list is padded with far-apart
rows to at least the MJX model's contact slots, and to the next power of two above the CPU state's
contact count where that holds more (CPU MuJoCo has no contact budget): nothing is cut, and a task
compiles one program per padding size. One call costs about a millisecond, against about 0.1 s for
`mjx.put_data` plus eager JAX.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mopa_jax.envs.base import Env

# MjData fields the observations and rewards read (besides the contact list).
MIRRORED = ("qpos", "qvel", "xpos", "xquat", "xmat", "site_xpos", "site_xmat", "geom_xpos", "geom_xmat")


def contact_slots(env: Env) -> int:
    """Contact rows of the MJX model's data (the smallest padding of `mirror`)."""
    return _jitted(env)[1]


def mirror(env: Env, d: mujoco.MjData) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """(fields, contact geom (P, 2), dist (P,), includemargin (P,)) of CPU state `d`, padded as the module
    docstring says (padding rows are 1e9 apart: never touching)."""
    fields = {k: np.asarray(getattr(d, k), np.float32) for k in MIRRORED}
    for k in ("xmat", "site_xmat", "geom_xmat"):  # MuJoCo stores (n, 9), MJX (n, 3, 3)
        fields[k] = fields[k].reshape(-1, 3, 3)
    slots, n = contact_slots(env), int(d.ncon)
    rows = slots if n <= slots else 1 << (n - 1).bit_length()
    geom = np.zeros((rows, 2), np.int32)
    dist = np.full((rows,), 1e9, np.float32)
    margin = np.zeros((rows,), np.float32)
    if n:
        geom[:n] = d.contact.geom[:n]
        dist[:n] = d.contact.dist[:n]
        margin[:n] = d.contact.includemargin[:n]
    return fields, geom, dist, margin


def twin_observe_reward(env: Env, d: mujoco.MjData) -> tuple[jax.Array, jax.Array, jax.Array, dict]:
    """(obs, reward, success, reward terms) of `env` at CPU state `d` (after its kinematics, and its contacts
    where the reward reads them), as device arrays."""
    return _jitted(env)[0](*mirror(env, d))


@functools.lru_cache(maxsize=64)
def _jitted(env: Env):
    template = mjx.make_data(env.mjx_model)

    def observe_reward(fields, contact_geom, contact_dist, contact_margin):
        data = template.replace(**{k: jnp.asarray(v, jnp.float32) for k, v in fields.items()})
        contact = template._impl.contact
        n = contact_dist.shape[0]
        contact = jax.tree.map(lambda x: _pad(x, n), contact).replace(
            geom=contact_geom, dist=contact_dist.astype(jnp.float32), includemargin=contact_margin.astype(jnp.float32))
        data = data.replace(_impl=data._impl.replace(contact=contact))
        reward, success, terms = env._reward(data)
        return env._observe(data), reward, success, terms

    return jax.jit(observe_reward), int(template._impl.contact.dist.shape[0])


def _pad(x: jax.Array, n: int) -> jax.Array:
    """`x` with its leading (contact) axis zero-padded to `n` rows (`mirror` never gives fewer than the slots)."""
    if x.ndim == 0 or x.shape[0] == n:
        return x
    return jnp.concatenate([x, jnp.zeros((n - x.shape[0],) + x.shape[1:], x.dtype)])

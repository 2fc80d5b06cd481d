"""Data-parallel training over the visible devices of one host (jax.sharding; issue 8).

The trainer always builds a 1-D `Mesh` of `devices` devices with one axis, `ENV_AXIS`, and places its
device state with the shardings below; jit's automatic partitioning (GSPMD) does the rest. With one device
every sharding is a no-op, so single-device training runs the same code.

- `RolloutState`: every field is split along its leading env axis (num_envs / devices envs per device),
  except the collector's PRNG key, which is replicated.
- `ReplayState`: the ring buffer's rows are split along the capacity axis (capacity / devices rows per
  device); the write position and size are replicated. A sampled batch is split along the batch axis,
  so each device computes the losses of batch_size / devices transitions and XLA sums the gradients
  across devices (all-reduce): the update equals the single-device update of the whole batch.
- The agent state (parameters, optimiser states) and PRNG keys are replicated.

The host still sees the whole env batch after `jax.device_get`, so one planner pool serves every device.
Only single-host runs are supported (`check_single_host`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

ENV_AXIS = "envs"


def resolve_devices(devices: int, num_envs: int, batch_size: int, replay_capacity: int) -> int:
    """The device count to use: `devices`, or all visible devices when 0.

    Raises ValueError if it exceeds the visible devices or, for 0, if the visible count does not divide num_envs,
    batch_size and replay_capacity (each is split evenly across devices). A config's own `devices` is checked
    against those sizes where the config is (`TrainConfig`), not here.
    """
    visible = jax.local_device_count()
    n = devices or visible
    if n > visible:
        raise ValueError(f"devices = {n}, but only {visible} device(s) are visible")
    if not devices:
        for name, value in (("num_envs", num_envs), ("batch_size", batch_size), ("replay_capacity", replay_capacity)):
            if value % n:
                raise ValueError(f"the {n} visible devices (devices = 0) must divide {name} = {value}; set --devices")
    return n


def check_single_host() -> None:
    """Raise if JAX runs on several processes: the trainer's host code expects every shard to be local."""
    if jax.process_count() > 1:
        raise NotImplementedError(f"multi-host training is not supported (jax.process_count() = "
                                  f"{jax.process_count()}); run on one host with --devices")


def make_mesh(num_devices: int) -> Mesh:
    """A 1-D mesh over the first `num_devices` local devices, axis `ENV_AXIS`."""
    return Mesh(np.asarray(jax.local_devices()[:num_devices]), (ENV_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def split_leading(mesh: Mesh) -> NamedSharding:
    """The leading axis is split across the mesh."""
    return NamedSharding(mesh, PartitionSpec(ENV_AXIS))


def rollout_shardings(mesh: Mesh, rs: Any) -> Any:
    """Shardings of a `RolloutState` (a pytree of the same structure): env axis split, `key` replicated."""
    return jax.tree.map(lambda _: split_leading(mesh), rs).replace(key=replicated(mesh))


def replay_shardings(mesh: Mesh, replay: Any) -> Any:
    """Shardings of a `ReplayState`: rows split, `insert_pos` / `size` replicated."""
    rep = replicated(mesh)
    return replay.replace(data=jax.tree.map(lambda _: split_leading(mesh), replay.data), insert_pos=rep, size=rep)


@dataclass(frozen=True)
class Shardings:
    """Where a training run's device state lives on `mesh`, decided once per config (`run_shardings`) and handed
    to every compiled step of it."""

    mesh: Mesh
    replicated: NamedSharding  # the agent, the run statistics, PRNG keys
    env_split: NamedSharding  # a batch's leading axis: actions, waypoint targets, a sampled replay batch
    rollout: Any  # a RolloutState of shardings (`rollout_shardings`)
    replay: Any  # a ReplayState of shardings (`replay_shardings`)


def run_shardings(mesh: Mesh, rollout: Any, replay: Any) -> Shardings:
    """The `Shardings` of a run on `mesh` whose rollout and replay states have the structure of `rollout` and
    `replay` (shapes, e.g. from `jax.eval_shape`)."""
    return Shardings(mesh=mesh, replicated=replicated(mesh), env_split=split_leading(mesh),
                     rollout=rollout_shardings(mesh, rollout), replay=replay_shardings(mesh, replay))

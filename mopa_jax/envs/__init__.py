"""Task registry: `make(name, **overrides)` builds one of the paper's four tasks or our `reach2d` (the quick start's).

Overrides are either `TaskPreset` fields (`dq_step`, `dq_mp`, `omega`, `reuse_m`, `reward_scale`,
`horizon`, `planner` (a `PlannerConfig`), ...) or options of the task's builder (e.g. `obstacles=False` where a
task offers it). Unknown names raise a `ValueError` that lists what is accepted.

`make` returns the same frozen `Env` for the same task, preset and options, so every user of a task in a
process (the trainer, the evaluator, the Gymnasium wrapper, the benchmarks, the tests) shares its jitted
steps (`rollout.compile_step_envs`) instead of tracing and compiling them again. Envs that differ only in the
horizon share one object's models and compiled physics (`Env.with_horizon`: the time limit is data).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import inspect
from typing import Any, Callable

from mopa_jax.config import TASK_PRESETS, TaskPreset
from mopa_jax.envs.base import Env, EnvState, autoreset_step, batch_reset, batch_step

# name -> "module:builder"; builders take (preset, **task_options) and are imported lazily.
_REGISTRY: dict[str, str] = {
    "push2d": "mopa_jax.envs.push2d:make_push2d",
    "reach2d": "mopa_jax.envs.reach2d:make_reach2d",
    "sawyer_push": "mopa_jax.envs.sawyer_push:make_sawyer_push",
    "sawyer_lift": "mopa_jax.envs.sawyer_lift:make_sawyer_lift",
    "sawyer_assembly": "mopa_jax.envs.sawyer_assembly:make_sawyer_assembly",
}

TASK_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def _builder(name: str) -> Callable[..., Env]:
    if name not in _REGISTRY:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASK_NAMES)}")
    module, attr = _REGISTRY[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name == module:
            raise ValueError(f"task {name!r} is registered but not implemented yet ({module})") from err
        raise
    return getattr(mod, attr)


def default_preset(name: str) -> TaskPreset:
    """The paper's preset for task `name`."""
    _builder(name)
    return TASK_PRESETS[name]()


def max_step_reward(name: str) -> float:
    """Task `name`'s largest shaped reward of one env step before the success bonus (`Env.MAX_STEP_REWARD` of the
    class its builder returns), without building the task."""
    return float(inspect.signature(_builder(name), eval_str=True).return_annotation.MAX_STEP_REWARD)


def make(name: str, **overrides: Any) -> Env:
    """Build task `name` ("push2d", "reach2d", "sawyer_push", "sawyer_lift", "sawyer_assembly").

    Args:
      name: registry name.
      **overrides: TaskPreset fields and task-builder options.
    Returns:
      The frozen `Env`; the same object for the same resolved preset and options (module docstring).
    """
    builder = _builder(name)
    preset_fields = {f.name for f in dataclasses.fields(TaskPreset)}
    builder_options = set(inspect.signature(builder).parameters) - {"preset"}
    unknown = sorted(set(overrides) - preset_fields - builder_options)
    if unknown:
        raise ValueError(
            f"unknown option(s) {unknown} for task {name!r}; valid: preset fields {sorted(preset_fields)}"
            + (f" and task options {sorted(builder_options)}" if builder_options else ""))
    preset = TASK_PRESETS[name]().replace(**{k: v for k, v in overrides.items() if k in preset_fields})
    defaults = inspect.signature(builder).parameters
    options = tuple(sorted((k, v) for k, v in overrides.items()
                           if k in builder_options and not _is_default(defaults[k].default, v)))
    try:
        hash((preset, options))
    except TypeError:  # an unhashable option value: build a private Env
        return builder(preset=preset, **dict(options))
    return _with_horizon(_build(name, preset.replace(horizon=TASK_PRESETS[name]().horizon), options),
                         preset.horizon)


def _is_default(default: Any, value: Any) -> bool:
    """Whether a builder option `value` is its default (then it is left out of the cache key, so that
    `make(name, physics="lean")` is `make(name)`)."""
    try:
        return type(value) is type(default) and bool(value == default)
    except Exception:  # an option whose == is not a plain bool (arrays): keep it
        return False


# Large enough that a long process (the test suite makes ~50 variants) never rebuilds an Env: a rebuilt Env is
# a new object, so its jitted steps would be traced again (10-40 s each on a 2-core CPU).
@functools.lru_cache(maxsize=256)
def _with_horizon(env: Env, horizon: int) -> Env:
    return env.with_horizon(horizon)


@functools.lru_cache(maxsize=256)
def _build(name: str, preset: TaskPreset, options: tuple) -> Env:
    """The task built once per (name, resolved preset, builder options): see the module docstring."""
    return _builder(name)(preset=preset, **dict(options))



__all__ = ["Env", "EnvState", "TASK_NAMES", "autoreset_step", "batch_reset", "batch_step",
           "default_preset", "make", "max_step_reward"]

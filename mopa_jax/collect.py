"""One iteration of the batched collector on a config's compiled steps (`train.DeviceSteps`), shared by
training and evaluation: decide (device) -> planner round trip (host, `planner_link`) -> advance (device,
with the replay insert unless `store` is False). `rollout.decide` / `rollout.advance` are the pure functions
these compiled steps split up."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import jax

if TYPE_CHECKING:
    from mopa_jax.metrics import PhaseTimer
    from mopa_jax.planner_link import Lane, PlanCounters, PlannerLink
    from mopa_jax.rollout import PlanRequests, RolloutState, StepOutput
    from mopa_jax.train import DeviceSteps


def decide(steps: "DeviceSteps", rs: "RolloutState", policy_params: Any, key: jax.Array, random_actions: bool = False,
           deterministic: bool = False) -> tuple["RolloutState", "PlanRequests"]:
    """`rollout.decide` on the device: (rollout state, planner requests)."""
    u = steps.sample_actions(rs.env.obs, policy_params, key, random_actions=random_actions,
                             deterministic=deterministic)
    return steps.route(rs, u)


def advance(steps: "DeviceSteps", rs: "RolloutState", replay: Any, key: jax.Array, store: bool = True
            ) -> tuple["RolloutState", Any, "StepOutput"]:
    """`rollout.advance` on the device, storing its transitions in `replay` unless `store` is False."""
    target, stepping, q_ref = steps.step_targets(rs)
    env_state, stepped = steps.step_envs(rs.env, target, stepping, q_ref)
    return steps.finish_and_store(rs, replay, env_state, stepped, key, store)


def collect_step(steps: "DeviceSteps", link: "PlannerLink | None", lane: "Lane | None", rs: "RolloutState",
                 replay: Any, policy_params: Any, key_decide: jax.Array, key_advance: jax.Array, *,
                 random_actions: bool = False, deterministic: bool = False, store: bool = True,
                 counters: "PlanCounters | None" = None, timer: "PhaseTimer | None" = None,
                 on_step: Callable[..., None] | None = None) -> tuple["RolloutState", Any, "StepOutput"]:
    """decide -> submit the planner requests on `lane` -> deliver its finished plans -> advance.

    Without a `link` (the baselines) no request leaves the device. `counters` counts the delivered plans;
    `timer` gets the "decide" and "planner_wait" laps (the caller times the advance, which it syncs on);
    `on_step(rs_before, out, rs_after)` sees the advance. Returns (rollout state, replay, step output).
    """
    rs, requests = decide(steps, rs, policy_params, key_decide, random_actions, deterministic)
    if link is not None:
        link.submit(lane, jax.device_get(requests))
        if timer is not None:
            timer.lap("decide")
        rs = link.deliver(lane, rs, counters)
        if timer is not None:
            timer.lap("planner_wait")
    rs_before = rs
    rs, replay, out = advance(steps, rs, replay, key_advance, store)
    if on_step is not None:
        on_step(rs_before, out, rs)
    return rs, replay, out

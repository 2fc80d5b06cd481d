"""One iteration of the batched collector on a config's compiled steps (`programs.DeviceSteps`), shared by training
and evaluation: decide (device) -> planner round trip (host, `planner_link`) -> advance (device).

Training's advance stores its transitions in the replay and counts them in the device `programs.RunStats`
(`advance_and_store`); evaluation's keeps only the ended episodes (`advance_episodes`). The planner round trip
(`plan`) is the iteration's one blocking device-to-host read, the planner requests, and its one upload, the
finished plans; an iteration without a planner link reads nothing. Decide is `rollout.sample_actions` ->
`rollout.route_decisions`, advance `rollout.step_targets` -> `step_envs` -> `finish_step`, each compiled apart.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax

if TYPE_CHECKING:
    from mopa_jax.training.metrics import PhaseTimer
    from mopa_jax.training.planner_link import Lane, PlanCounters, PlannerLink
    from mopa_jax.training.programs import DeviceSteps, RunStats
    from mopa_jax.rollout import EpisodeStats, PlanRequests, RolloutState, StepOutput


def decide(steps: "DeviceSteps", rs: "RolloutState", policy_params: Any, key: jax.Array,
           random_actions: jax.Array | bool = False, deterministic: bool = False
           ) -> tuple["RolloutState", "PlanRequests"]:
    """Decide on the device (`sample_actions` -> `route`): (rollout state, planner requests). `random_actions` may
    be a device flag (`RunStats.warmup`): nothing is read back."""
    u = steps.decide.sample_actions(rs.env.obs, policy_params, key, random_actions, deterministic=deterministic)
    return steps.decide.route(rs, u)


def plan(link: "PlannerLink | None", lane: "Lane | None", rs: "RolloutState", requests: "PlanRequests",
         counters: "PlanCounters | None" = None, timer: "PhaseTimer | None" = None, read_with: Any = None,
         active: int | None = None) -> tuple["RolloutState", Any]:
    """Submit the planner requests on `lane` (the one blocking read, which also brings `read_with` to the host)
    and deliver its finished plans (the upload); without a `link` (the baselines) nothing leaves the device.
    `counters` counts the delivered plans; `timer` gets the "decide" and "planner_wait" laps. The delivery waits
    for a plan once every env waits for one, or every one of `active` envs (the rest `IDLE`). Returns (rollout
    state, `read_with` on the host; None without a link)."""
    if link is None:
        return rs, None
    requests, extra = jax.device_get((requests, read_with))
    link.submit(lane, requests)
    if timer is not None:
        timer.lap("decide")
    rs = link.deliver(lane, rs, counters, block=None if active is None else len(lane.waiting) >= active)
    if timer is not None:
        timer.lap("planner_wait")
    return rs, extra


def advance_and_store(steps: "DeviceSteps", rs: "RolloutState", replay: Any, stats: "RunStats", key: jax.Array
                      ) -> tuple["RolloutState", Any, "RunStats", "StepOutput"]:
    """Training's advance on the device: its transitions into `replay`, its counts into `stats`.
    Returns (rollout state, replay, stats, step output)."""
    target, stepping, q_ref = steps.advance.step_targets(rs)
    env_state, stepped = steps.advance.step_envs(rs.env, target, stepping, q_ref)
    return steps.advance.finish_and_store(rs, replay, stats, env_state, stepped, key)


def advance_episodes(steps: "DeviceSteps", rs: "RolloutState", key: jax.Array
                     ) -> tuple["RolloutState", "EpisodeStats", jax.Array, jax.Array]:
    """Evaluation's advance on the device: no replay, no reuse; an env whose episode ended goes `IDLE`. Returns
    (rollout state, the episodes that ended, the stepping envs whose step may have dropped a contact, the env
    steps taken)."""
    target, stepping, q_ref = steps.advance.step_targets(rs)
    env_state, stepped = steps.advance.step_envs(rs.env, target, stepping, q_ref)
    return steps.advance.finish_episodes(rs, env_state, stepped, key)

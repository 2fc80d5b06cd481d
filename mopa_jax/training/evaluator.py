"""Evaluation episodes on fresh envs with the training loop's collector (`collect`).

An evaluation of a policy is the first episode of each of `episodes` fresh envs. `Evaluator.run_many` evaluates up
to `policies` policies (the agents of several evaluation points) in one batch of `num_envs` rows (by default the
training's batch, `TrainConfig.eval_envs`):
rows [k E, (k + 1) E) play policy k's E episodes (`rollout.sample_policy_groups`), the rows past them are `IDLE`
from the start, and an env whose first episode ended goes `IDLE` (`programs.finish_episodes`): nothing steps
twice, so an evaluation costs the env steps of its episodes (`eval_env_steps`), and K policies share every
physics call. The training's batch size compiles no physics of its own for evaluation. With more episodes than
envs, one policy is evaluated in rounds of `num_envs` envs and the first `episodes` episodes are kept.

It uses the training's compiled decide and physics and evaluation's own finish (`collect.advance_episodes`: no
replay, no run statistics), the planner requests on the link's evaluation lane (`planner_link.EVAL_ID_OFFSET`),
and returns per policy the mean success rate, return, contact force, episode length and planner fraction, the
env steps the evaluation ran, and those of its steps whose lean contact budget may have dropped a contact
(`eval_contact_overflow_steps`; the training steps' count is the metrics column `contact_overflow_steps`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mopa_jax.training import collect
from mopa_jax.training.planner_link import EVAL_ID_OFFSET, Lane

if TYPE_CHECKING:
    from mopa_jax.training.planner_link import PlannerLink
    from mopa_jax.training.programs import DeviceSteps
    from mopa_jax.rollout import EpisodeStats

EPISODE_FIELDS = ("success", "ret", "length", "contact_force", "planner_fraction")  # of `rollout.EpisodeStats`


def record_first(first: dict[str, np.ndarray], done: np.ndarray, episodes: "EpisodeStats") -> np.ndarray:
    """Write the envs' first ended episodes of host-side `episodes` into `first` (per field, (N,)); returns
    the envs whose first episode has ended by now."""
    new = np.asarray(episodes.mask) & ~done
    for k in first:
        first[k][new] = np.asarray(getattr(episodes, k))[new]
    return done | new


def summarize(stats: dict[str, list[float]], take: int) -> dict[str, float]:
    """The metrics of the first `take` episodes of `stats` (per `EPISODE_FIELDS`, a list over episodes)."""
    mean = {k: float(np.mean(v[:take])) for k, v in stats.items()}
    return {"success_rate": mean["success"], "return": mean["ret"], "contact_force": mean["contact_force"],
            "episode_length": mean["length"], "mp_fraction": mean["planner_fraction"]}


def policies_per_batch(num_envs: int, episodes: int, limit: int = 0) -> int:
    """How many policies one evaluation batch of `num_envs` envs holds at `episodes` episodes each (at least 1;
    at most `limit` if > 0)."""
    fit = max(1, num_envs // episodes)
    return min(fit, limit) if limit > 0 else fit


class Evaluator:
    """Evaluation episodes of a config's compiled steps.

    Args:
      device_steps: the `programs.DeviceSteps` (its `eval_deterministic`, `train_config.Algorithm.eval_deterministic`,
        picks the policy's sampling mode: the MoPA-SAC scripts evaluate the stochastic policy, the SAC baselines
        and TD3 the deterministic one).
      link: the trainer's `PlannerLink` (None: no planner).
      num_envs / episodes: the batch and the number of episodes per policy.
      policies: the most policies one batch evaluates (0: as many as fit, `policies_per_batch`).
    Attributes:
      policies: the policies one `run_many` call takes.
    """

    def __init__(self, device_steps: "DeviceSteps", link: "PlannerLink | None", num_envs: int, episodes: int,
                 policies: int = 0):
        self.device_steps, self.link, self.num_envs, self.episodes = device_steps, link, num_envs, episodes
        self.policies = policies_per_batch(num_envs, episodes, policies)

    def run(self, agent_state: Any, key: jax.Array, on_step: Callable[..., None] | None = None) -> dict[str, float]:
        """The metrics of `episodes` episodes of one agent from `key` (`run_many` of one)."""
        return self.run_many([agent_state], key, on_step)[0]

    def run_many(self, agent_states: Sequence[Any], key: jax.Array, on_step: Callable[..., None] | None = None
                 ) -> list[dict[str, float]]:
        """The metrics of `episodes` episodes of each of up to `policies` agents from `key`, in one batch;
        `on_step(rs_before, episodes, rs_after)`, if given, sees every `advance` (e.g. `video.EpisodeRecorder`:
        policy k's first env is env k * episodes)."""
        k = len(agent_states)
        if not 1 <= k <= self.policies:
            raise ValueError(f"run_many takes 1 to {self.policies} agents, got {k}")
        # Padded to `policies` with the last agent (its extra rows stay IDLE), so every call has one shape.
        padded = list(agent_states) + [agent_states[-1]] * (self.policies - k)
        stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *[a.policy_params for a in padded])
        group = min(self.episodes, self.num_envs)
        stats: list[dict[str, list[float]]] = [{f: [] for f in EPISODE_FIELDS} for _ in range(k)]
        overflow, env_steps = 0, 0
        for _ in range(math.ceil(self.episodes / self.num_envs)):  # one round unless episodes > num_envs
            first, key, round_overflow, round_steps = self._round(stacked, k * group, group, key, on_step)
            overflow, env_steps = overflow + round_overflow, env_steps + round_steps
            for p in range(k):
                for f in EPISODE_FIELDS:
                    stats[p][f].extend(first[f][p * group:(p + 1) * group].tolist())
        # The overflow and env step counts are the batch's: one figure for the policies evaluated together.
        return [{**summarize(s, self.episodes), "eval_contact_overflow_steps": overflow, "eval_env_steps": env_steps}
                for s in stats]

    def _round(self, stacked_params: Any, active: int, group: int, key: jax.Array,
               on_step: Callable[..., None] | None) -> tuple[dict[str, np.ndarray], jax.Array, int, int]:
        """One round: every env of a fresh batch below `active` until its first episode ends (then `IDLE`), rows
        [k group, (k + 1) group) acting with policy k of `stacked_params`; the outstanding plans are then
        waited for and dropped. Returns (first episodes per field, key, env steps of the round whose contact
        budget may have dropped a contact: `rollout.StepOutput.contact_overflow`, env steps of the round)."""
        n, steps = self.num_envs, self.device_steps
        key, init_key = jax.random.split(key)
        rs = steps.init_rollout(init_key, n)
        if active < n:
            rs = steps.decide.idle_from(rs, active)
        done = np.arange(n) >= active
        first = {f: np.zeros(n) for f in EPISODE_FIELDS}
        lane = Lane(EVAL_ID_OFFSET)
        overflow, env_steps = 0, 0
        while not done.all():
            key, k_decide, k_advance = jax.random.split(key, 3)
            u = steps.decide.sample_policy_groups(rs.env.obs, stacked_params, k_decide, group_size=group,
                                                  deterministic=steps.eval_deterministic)
            rs, requests = steps.decide.route(rs, u)
            rs_before, _ = collect.plan(self.link, lane, rs, requests, active=int((~done).sum()))
            rs, episodes, step_overflow, stepped = collect.advance_episodes(steps, rs_before, k_advance)
            if on_step is not None:
                on_step(rs_before, episodes, rs)
            episodes, step_overflow, stepped = jax.device_get((episodes, step_overflow, stepped))
            done = record_first(first, done, episodes)
            overflow += int(step_overflow)
            env_steps += int(stepped)
        if self.link is not None:
            self.link.drain(lane)
        return first, key, overflow, env_steps

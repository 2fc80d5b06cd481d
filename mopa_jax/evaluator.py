"""Evaluation episodes on fresh envs with the training loop's collector (`collect`).

`Evaluator.run` plays `episodes` episodes, the first episode of each env in rounds of `num_envs`, with the
training's compiled decide and physics and evaluation's own finish (`collect.advance_episodes`: no replay, no
run statistics), the planner requests on the link's evaluation lane (`planner_link.EVAL_ID_OFFSET`), and returns
the mean success rate, return, contact force, episode length and planner fraction, and the env steps of the
evaluation whose lean contact budget may have dropped a contact (`eval_contact_overflow_steps`; the training
steps' count is the metrics column `contact_overflow_steps`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable

import jax
import numpy as np

from mopa_jax import collect
from mopa_jax.planner_link import EVAL_ID_OFFSET, Lane

if TYPE_CHECKING:
    from mopa_jax.planner_link import PlannerLink
    from mopa_jax.programs import DeviceSteps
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


class Evaluator:
    """Evaluation episodes of a config's compiled steps.

    Args:
      steps: the `programs.DeviceSteps` (its `eval_deterministic`, `train_config.Algorithm.eval_deterministic`,
        picks the policy's sampling mode: the MoPA-SAC scripts evaluate the stochastic policy, the SAC baselines
        and TD3 the deterministic one).
      link: the trainer's `PlannerLink` (None: no planner).
      num_envs / episodes: the batch and the number of episodes.
    """

    def __init__(self, steps: "DeviceSteps", link: "PlannerLink | None", num_envs: int, episodes: int):
        self.steps, self.link, self.num_envs, self.episodes = steps, link, num_envs, episodes

    def run(self, agent_state: Any, key: jax.Array, on_step: Callable[..., None] | None = None) -> dict[str, float]:
        """The metrics of `episodes` episodes from `key`; `on_step(rs_before, episodes, rs_after)`, if given, sees
        every `advance` (e.g. `video.EpisodeRecorder`)."""
        stats: dict[str, list[float]] = {k: [] for k in EPISODE_FIELDS}
        overflow = 0
        for _ in range(math.ceil(self.episodes / self.num_envs)):
            first, key, round_overflow = self._round(agent_state, key, on_step)
            overflow += round_overflow
            for k in stats:
                stats[k].extend(first[k].tolist())
        return {**summarize(stats, self.episodes), "eval_contact_overflow_steps": overflow}

    def _round(self, agent_state: Any, key: jax.Array, on_step: Callable[..., None] | None
               ) -> tuple[dict[str, np.ndarray], jax.Array, int]:
        """One round: every env of a fresh batch until its first episode ends; its outstanding plans are then
        waited for and dropped. Returns (first episodes per field, key, env steps of the round whose contact
        budget may have dropped a contact: `rollout.StepOutput.contact_overflow`)."""
        n = self.num_envs
        key, init_key = jax.random.split(key)
        rs = self.steps.init_rollout(init_key)
        done = np.zeros(n, bool)
        first = {k: np.zeros(n) for k in EPISODE_FIELDS}
        lane = Lane(EVAL_ID_OFFSET)
        overflow = 0
        while not done.all():
            key, k_decide, k_advance = jax.random.split(key, 3)
            rs, requests = collect.decide(self.steps, rs, agent_state.policy_params, k_decide,
                                          deterministic=self.steps.eval_deterministic)
            rs_before, _ = collect.plan(self.link, lane, rs, requests)
            rs, episodes, step_overflow = collect.advance_episodes(self.steps, rs_before, k_advance)
            if on_step is not None:
                on_step(rs_before, episodes, rs)
            episodes, step_overflow = jax.device_get((episodes, step_overflow))
            done = record_first(first, done, episodes)
            overflow += int(step_overflow)
        if self.link is not None:
            self.link.drain(lane)
        return first, key, overflow

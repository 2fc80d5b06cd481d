"""Learning regression: MoPA-SAC learns 2D Reach behind a wall (real MJX, real OMPL pool, CPU, seeded).

The README quick start's settings (`mopa_jax/envs/reach2d.py`, results/README.md), stopped at STEPS env steps.
Three checks on the trained agent:

1. Success: the best of the evaluations at 5,000, 10,000 and 12,500 env steps reaches THRESHOLD (from the near-fixed
   start an evaluation's episodes mostly succeed or fail together).
2. Staying learned: the final evaluation (12,500 env steps, the agent the run ends with) reaches FINAL_THRESHOLD too:
   a policy that learned and then collapsed (results/README.md, issue 37) fails here even if its best evaluation passed.
3. Value calibration: on 32 or more fresh evaluation episodes, the critic's estimate Q(s0, u0) of each episode's first
   decision against the return the episode then earned, discounted per env step (sum_t gamma^t * scale * r_t, t
   counting the env steps along planned paths too: the semi-MDP return of paper Sec. 3.2), averaged over the
   episodes that ended in success (a time-limit end is not terminal: the critic values the time after it).

Measured on the reach2d preset as it is (critics with LayerNorm; reproducible mode, so the same run every time;
seed 0, 16-episode evaluations; calibration as mean Q vs mean discounted return over the successful calibration
episodes), 2026-12-24: 0.875 / 1.0 / 1.0 at 5,000 / 10,000 / 12,500 env steps, Q 72.96 vs 74.12 (32 of 32
episodes, 1.6% under): every check passes; the whole test 171 s on the shared 2-core CPU. Broken once each:
- SMDP discount (gamma per decision instead of gamma^H in `agents.sac.smdp_discount`): 1.0 / 1.0 / 1.0, but Q 89.8
  vs 68.4 (32 of 32: 31% over), so check 3 fails; a 30-40 env-step episode of ~7 decisions is valued as if it
  lasted 7 steps.
- planner routing (no action planned): 0.0 / 0.0 / 0.0, checks 1 and 2 fail.
- SAC update (the actor never updated): 0.0 / 0.0625 / 0.125, checks 1 and 2 fail.
With the plain critics (`--no-critic-layer-norm`) check 3 failed (Q 21% under the return) and, at other code states,
check 2 (results/README.md).
"""

from __future__ import annotations

import csv

import jax
import numpy as np
import pytest

from mopa_jax.training import train
from mopa_jax.training.evaluate import load_agent
from mopa_jax.training.evaluator import Evaluator
from mopa_jax.training.train_config import resolve_config

# The README quick start's settings, stopped at STEPS env steps, with evaluations (16 episodes) at 5,000, 10,000
# and STEPS.
STEPS = 12_500
LEARN = ["--env", "reach2d", "--num-envs", "8", "--start-steps", "1000", "--updates-per-transition", "2",
         "--hidden", "128", "128", "--batch-size", "128", "--total-steps", str(STEPS), "--eval-interval", "5000",
         "--eval-episodes", "16", "--no-progress", "--status-interval-s", "0"]
THRESHOLD = 0.5
FINAL_THRESHOLD = 0.5  # a collapse ends at 0.0-0.16 of the episodes (results/README.md)
CALIBRATION = 0.2  # |mean Q(s0, u0) - mean discounted return| / |mean discounted return|
MIN_CALIBRATION_EPISODES = 8  # successful first episodes to average over
MIN_CALIBRATION_ROUNDS, MAX_CALIBRATION_ROUNDS = 4, 12  # rounds of num_envs first episodes (a policy that
# wandered succeeds less often: up to 12 rounds to find its successes)


class FirstEpisodeReturns:
    """`Evaluator.run`'s `on_step` for one round: each env's first decision (obs, action), and the discounted return
    and success of its first episode (the return from the per-step change of the rollout's undiscounted one)."""

    def __init__(self, num_envs: int, gamma: float):
        self.gamma = gamma
        self.done = np.zeros(num_envs, bool)
        self.success = np.zeros(num_envs, bool)
        self.discounted = np.zeros(num_envs)
        self.first_decision = None

    def __call__(self, before, episodes, after) -> None:
        if self.first_decision is None:  # every env decides at the round's first step
            self.first_decision = jax.device_get((before.option_obs, before.option_action))
        ret_before, t, ret_after, ended, ended_ret, success = jax.device_get(
            (before.ep_return, before.ep_length, after.ep_return, episodes.mask, episodes.ret, episodes.success))
        reward = np.where(ended, ended_ret, ret_after) - ret_before  # 0 for an env that did not step
        live = ~self.done
        self.discounted[live] += self.gamma ** t[live] * reward[live]
        self.success[live & ended] = success[live & ended]
        self.done |= ended


def value_calibration(trainer: train.Trainer, agent, seed: int = 0) -> dict[str, np.ndarray]:
    """Per first episode of rounds of the trainer's evaluation (MIN_CALIBRATION_ROUNDS, then more until
    MIN_CALIBRATION_EPISODES succeeded, at most MAX_CALIBRATION_ROUNDS): the critic's estimate of its first decision
    `q` (mean of the twin critics), its scaled discounted return `g` and its `success`."""
    steps, n = trainer.device_steps, trainer.config.num_envs
    evaluator = Evaluator(steps, trainer.link, n, n)
    out = {"q": [], "g": [], "success": []}
    for r in range(MAX_CALIBRATION_ROUNDS):
        if r >= MIN_CALIBRATION_ROUNDS and sum(x.sum() for x in out["success"]) >= MIN_CALIBRATION_EPISODES:
            break
        tracker = FirstEpisodeReturns(n, steps.agent_config.gamma)
        evaluator.run(agent, jax.random.PRNGKey(1000 * seed + r), on_step=tracker)
        obs, action = tracker.first_decision
        out["q"].append(np.asarray(steps.networks.q_apply(agent.q_params, obs, action)).mean(axis=-1))
        out["g"].append(steps.agent_config.reward_scale * tracker.discounted)
        out["success"].append(tracker.success)
    return {k: np.concatenate(v) for k, v in out.items()}


def calibration_error(cal: dict[str, np.ndarray]) -> tuple[float, float, int]:
    """(mean Q(s0, u0), mean discounted return, episodes) over the episodes that ended in success: their return is
    complete, while a time-limit end (not terminal: the critic bootstraps past it) leaves its return unfinished."""
    ok = cal["success"]
    if not ok.any():
        return float("nan"), float("nan"), 0
    return float(np.mean(cal["q"][ok])), float(np.mean(cal["g"][ok])), int(ok.sum())


# `slow`: CI runs the same training as the README quick start (the preset's 12,500 env steps, eval every 2,500) and
# fails unless its best evaluation reaches THRESHOLD (.ci/run), so the default suite does not train it twice.
@pytest.mark.slow
def test_mopa_sac_learns_reach2d(tmp_path):
    cfg = resolve_config(LEARN + ["--seed", "0", "--log-dir", str(tmp_path)])
    trainer = train.Trainer(cfg)
    try:
        trainer.run()
        agent, _ = load_agent(trainer.device_steps, tmp_path / "checkpoint")
        cal = value_calibration(trainer, agent)
    finally:
        trainer.close()
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    q0, g0, n_ok = calibration_error(cal)
    print(f"eval success {[(r['env_steps'], r['success_rate']) for r in rows]}; over {n_ok} successful episodes "
          f"Q(s0, u0) {q0:.2f}, discounted return {g0:.2f}; over all {len(cal['q'])}: {cal['q'].mean():.2f}, "
          f"{cal['g'].mean():.2f}")
    assert [int(r["env_steps"]) // 100 for r in rows] == [50, 100, 125]
    best = max(float(r["success_rate"]) for r in rows)
    assert best >= THRESHOLD, [(r["env_steps"], r["success_rate"]) for r in rows]
    assert float(rows[-1]["success_rate"]) >= FINAL_THRESHOLD, [(r["env_steps"], r["success_rate"]) for r in rows]
    assert n_ok >= MIN_CALIBRATION_EPISODES, f"only {n_ok} of {len(cal['q'])} calibration episodes succeeded"
    assert abs(q0 - g0) <= CALIBRATION * abs(g0), (q0, g0)

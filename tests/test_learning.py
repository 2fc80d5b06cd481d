"""Learning regression: MoPA-SAC learns 2D Reach behind a wall (real MJX, real OMPL pool, CPU, seeded).

The README quick start's settings (`mopa_jax/envs/reach2d.py`, results/README.md), stopped at STEPS env steps.
Measured on seeds 0-2 (8 eval episodes): MoPA-SAC's eval success at 10,000 / 12,500 env steps was 0.875 / 1.0,
1.0 / 1.0 and 1.0 / 1.0 (quick start runs: 0.0 / 1.0, 0.125 / 0.0, 1.0 / 1.0, 0.875 / 0.875), while SAC (direct
actions only) stayed at 0.0 to 20,000. From the near-fixed start an evaluation's episodes mostly succeed or fail
together, and a seed may dip at any evaluation (one quick start run ended at 0.0 after 0.75 at 5,000
steps), so the test takes the best of its evaluations at 5,000, 10,000 and 12,500 env steps: >= 0.75 in all 8
measured runs of these settings. With the planner routing broken (no action planned) the evaluations gave
0.0 / 0.0 / 0.0, with the actor never updated 0.06 / 0.19 / 0.0. A broken SMDP discount (gamma instead of
gamma^H) still learns this task and passed: tests/agents/test_sac.py checks gamma^H by hand.
"""

from __future__ import annotations

import csv

import pytest

from mopa_jax import train
from mopa_jax.train_config import resolve_config

# The README quick start's settings, stopped at STEPS env steps, with evaluations (16 episodes) at 5,000, 10,000
# and STEPS.
STEPS = 12_500
LEARN = ["--env", "reach2d", "--num-envs", "8", "--start-steps", "1000", "--updates-per-transition", "2",
         "--hidden", "128", "128", "--batch-size", "128", "--total-steps", str(STEPS), "--eval-interval", "5000",
         "--eval-episodes", "16", "--no-progress", "--status-interval-s", "0"]
THRESHOLD = 0.5


# `slow`: CI runs the same training as the README quick start (the preset's 12,500 env steps, eval every 2,500) and
# fails unless its best evaluation reaches THRESHOLD (.ci/run), so the default suite does not train it twice.
@pytest.mark.slow
def test_mopa_sac_learns_reach2d(tmp_path):
    cfg = resolve_config(LEARN + ["--seed", "0", "--log-dir", str(tmp_path)])
    trainer = train.Trainer(cfg)
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert [int(r["env_steps"]) // 100 for r in rows] == [50, 100, 125]
    best = max(float(r["success_rate"]) for r in rows)
    assert best >= THRESHOLD, [(r["env_steps"], r["success_rate"]) for r in rows]

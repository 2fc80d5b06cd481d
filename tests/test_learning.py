"""Learning regression: MoPA-SAC learns 2D Reach behind a wall (real MJX, real OMPL pool, CPU, seeded).

The threshold comes from measured seeds (README, results/README.md): with these settings MoPA-SAC's eval success
at STEPS env steps was MEASURED on seeds 0-2, while SAC (direct actions only) stayed at 0. A broken planner routing,
SMDP discount or SAC update drops it below the threshold (checked by breaking each once).
"""

from __future__ import annotations

import csv

import pytest

from mopa_jax import train
from mopa_jax.train_config import resolve_config

# The README quick start's settings, stopped at STEPS env steps with one evaluation (16 episodes) at the end.
STEPS = 12_500
LEARN = ["--env", "reach2d", "--num-envs", "8", "--start-steps", "1000", "--updates-per-transition", "2",
         "--hidden", "128", "128", "--batch-size", "128", "--total-steps", str(STEPS), "--eval-interval", str(STEPS),
         "--eval-episodes", "16", "--no-progress", "--status-interval-s", "0"]
THRESHOLD = 0.5


def test_mopa_sac_learns_reach2d(tmp_path):
    cfg = resolve_config(LEARN + ["--seed", "0", "--log-dir", str(tmp_path)])
    trainer = train.Trainer(cfg)
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    last = rows[-1]
    assert int(last["env_steps"]) >= STEPS
    assert float(last["success_rate"]) >= THRESHOLD, [(r["env_steps"], r["success_rate"]) for r in rows]

"""The tiny configs and helpers that the tests of the training package share (their shapes keep compiles shared)."""

import contextlib
import csv
import os
import re
from pathlib import Path


# Small and fast: reach2d (its MJX step is ~4 ms at 4 envs on a 2-core CPU, 2D Push's 100 substeps ~50-100 ms),
# 4 envs, 60-step episodes, a short warm-up, one planner worker.
TINY = ["--env", "reach2d", "--num-envs", "4", "--horizon", "60", "--start-steps", "200", "--eval-interval", "400",
        "--eval-episodes", "4", "--replay-capacity", "20000", "--planner-workers", "1", "--update-chunk", "32",
        "--batch-size", "64", "--ckpt-interval", "400", "--no-progress"]


@contextlib.contextmanager
def _cwd(path):
    """Run the block in working directory `path` (what a user's relative paths are relative to)."""
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


def _rows(log_dir: Path) -> list[dict]:
    return list(csv.DictReader((log_dir / "metrics.csv").open()))


def _status_steps(stdout: str, total: int) -> list[int]:
    """The env step counts of the status lines in `stdout` (`mopa_jax.training.status.format_status`)."""
    pattern = re.compile(rf"^\[ *\d+:\d\d\] ([\d,]+)/{total:,} env steps  \S+ steps/s  "
                         rf"success (\(no episode ended yet\)|[01]\.\d\d)  "
                         rf"(planner (-|[01]\.\d\d) \(\S+ plans/s\)  )?updates [\d,]+  (return -?\d+\.\d\d  )?"
                         rf"(H (-|\d+\.\d \(max \d+\))  )?(Q -?\d+\.\d \(bound -?\d+\.\d\)  )?time: decide \d+% "
                         rf"planner_wait \d+% env_step \d+% update \d+% eval \d+% checkpoint \d+% other \d+%$")
    matches = [pattern.match(line) for line in stdout.splitlines() if line.startswith("[")]  # not "done: ..."
    assert matches and all(matches), stdout[-2000:]
    return [int(m.group(1).replace(",", "")) for m in matches]


# Batch 4: the env tests' batch (tests/envs/conftest.py), so the trainer's physics step is their program (the
# horizon is data of the compiled step, not part of it).
SAWYER_TINY = ["--env", "sawyer_lift", "--num-envs", "4", "--horizon", "20", "--start-steps", "16",
               "--eval-interval", "60", "--eval-episodes", "2", "--replay-capacity", "2000", "--planner-workers", "1",
               "--update-chunk", "8", "--batch-size", "16", "--ckpt-interval", "60", "--no-progress"]

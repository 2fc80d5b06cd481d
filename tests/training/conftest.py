"""The fixtures that the tests of the training package share."""

import pytest

from mopa_jax.training import train
from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import TINY, _cwd


@pytest.fixture(scope="session")
def trainer():
    """A MoPA-SAC trainer with the TINY shapes (and its pool of one planner worker); its compiled steps are shared
    by the tests of the collector, the programs and the training loop."""
    t = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--log-dir", "unused"]))
    yield t
    t.close()


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A 400-step MoPA-SAC run with the TINY shapes (compiles shared with tests/training/test_train.py) and a video
    every eval, trained as the README's quick start is: `--log-dir` relative to the working directory. Read by the
    tests of `evaluate` and `video`."""
    base = tmp_path_factory.mktemp("eval")
    with _cwd(base):
        rc = train.main(TINY + ["--algo", "mopa_sac", "--total-steps", "400", "--log-dir", "run", "--video-every", "1"])
    assert rc == 0
    return base / "run"

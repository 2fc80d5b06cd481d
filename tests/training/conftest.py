"""The fixtures that the tests of the training package share."""

import pytest

from mopa_jax.training import train
from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import TINY


@pytest.fixture(scope="session")
def trainer():
    """A MoPA-SAC trainer with the TINY shapes (and its pool of one planner worker); its compiled steps are shared
    by the tests of the collector, the programs and the training loop."""
    t = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--log-dir", "unused"]))
    yield t
    t.close()

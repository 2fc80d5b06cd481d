"""`python -m mopa_jax.train`: train MoPA-SAC or a baseline (`mopa_jax.training.train`, whose docstring says how)."""

import sys

from mopa_jax.training.train import main

if __name__ == "__main__":
    sys.exit(main())

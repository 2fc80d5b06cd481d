"""`python -m mopa_jax.evaluate`: evaluate a trained agent (`mopa_jax.training.evaluate`, whose docstring says how)."""

import sys

from mopa_jax.training.evaluate import main

if __name__ == "__main__":
    sys.exit(main())

#!/bin/bash
# Source this on the GPU device machine (no package registry there): installs the carried wheels in .whl/
# (downloaded here with `python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 -d .whl ...`) into .site/ and puts it and the repo on PYTHONPATH.
#   . benchmarks/device_setup.sh
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site .whl/*.whl \
  2>&1 | grep -v "WARNING" || true
export PYTHONPATH=$PWD/.site:$PWD
export PYTHONUNBUFFERED=1
python3 -c "import sys, jax, mujoco, ompl; from mujoco import mjx; print('python', sys.version.split()[0], 'jax', jax.__version__, 'mujoco', mujoco.__version__, 'devices', jax.devices())" 2>&1 | grep -v -i "warp"

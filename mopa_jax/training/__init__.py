"""The host training loop (paper Alg. 1) and what only it uses: its configuration (`train_config`), the compiled
device programs (`programs`), one collection iteration (`collect`), the planner round trip (`planner_link`), the
evaluator, metrics, status lines, checkpoints, videos, the log dir (`run_dir`), and the two commands' code
(`train`, `evaluate`; `python -m mopa_jax.train` and `python -m mopa_jax.evaluate` call them).

The device core it drives (envs, agents, rollout, action modes, IK, replay, sharding) and the motion planner sit
in the package root, `envs/`, `agents/` and `planner/`, and import nothing from here.
"""

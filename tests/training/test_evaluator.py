"""The evaluation batch (`mopa_jax.training.evaluator`): what it costs, what it measures, several policies at once.

On TINY's shapes (reach2d, 4 envs, horizon 60: tests/training/tiny.py), so nothing compiles that the trainer tests
do not compile too (the grouped policy sample and the idle rows are small programs)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from mopa_jax.training import train
from mopa_jax.training.evaluator import policies_per_batch
from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import TINY

# The fixed policy u = tanh(atanh(u0)) = u0 on every joint (SAC's deterministic evaluation), evaluated from
# PRNGKey(3) by the evaluator as it was before evaluation batches (main at 58e9865: rounds of the whole training
# batch until every env had ended its first episode, then the first `eval_episodes` kept).
PINNED = {  # (episodes, u0): (return, contact force); success 0.0, length 60 (the time limit), no planner
    (4, 0.3): (-0.9620267748832703, 0.36305320262908936),
    (4, -0.6): (-2.2777690291404724, 3.667110860347748),
    (2, 0.3): (-0.9445265233516693, 0.3646230846643448),
    (2, -0.6): (-2.273849129676819, 3.680274248123169),
}


def fixed_policy(agent, u0: float):
    """`agent` whose policy mean is atanh(u0) for every observation (the mean head's kernel 0, its bias atanh(u0))."""
    def fix(path, x):
        name = jax.tree_util.keystr(path)
        if "mean" not in name:
            return x
        return jnp.zeros_like(x) if "kernel" in name else jnp.full_like(x, jnp.arctanh(u0))

    return agent.replace(policy_params=jax.tree_util.tree_map_with_path(fix, agent.policy_params))


@pytest.fixture(scope="module")
def sac_trainers(tmp_path_factory):
    """TINY SAC trainers (no planner pool) evaluating 4 and 2 episodes per policy: 1 and 2 policies a batch."""
    out = {}
    for episodes in (4, 2):
        cfg = resolve_config(TINY + ["--algo", "sac", "--eval-episodes", str(episodes),
                                     "--log-dir", str(tmp_path_factory.mktemp(f"e{episodes}"))])
        out[episodes] = train.Trainer(cfg, planner_pool=False)
    yield out
    for t in out.values():
        t.close()


def test_policies_per_batch():
    assert policies_per_batch(1024, 64) == 16 and policies_per_batch(1024, 64, limit=4) == 4
    assert policies_per_batch(8, 8) == 1 and policies_per_batch(4, 16) == 1  # more episodes than envs: rounds
    assert policies_per_batch(10, 3) == 3 and policies_per_batch(10, 3, limit=5) == 3


@pytest.mark.parametrize("episodes, u0", sorted(PINNED))
def test_a_fixed_policy_scores_what_it_scored_before_evaluation_batches(sac_trainers, episodes, u0):
    """Same measure: the first episode of each of `episodes` fresh envs, the same envs as before (the batch's first
    `episodes` rows), deterministic SAC; the other rows of the batch take no step."""
    t = sac_trainers[episodes]
    agent = fixed_policy(t.device_steps.init_agent(jax.random.PRNGKey(0)), u0)
    m = t.evaluator.run(agent, jax.random.PRNGKey(3))
    ret, force = PINNED[(episodes, u0)]
    assert m["success_rate"] == 0.0 and m["episode_length"] == 60.0 and m["mp_fraction"] == 0.0
    assert m["return"] == pytest.approx(ret, rel=1e-5) and m["contact_force"] == pytest.approx(force, rel=1e-5)
    assert m["eval_env_steps"] == episodes * 60  # its episodes' steps, not the batch's 4 x 60


def test_two_policies_share_one_batch_and_each_scores_as_if_alone(sac_trainers):
    """With 2 episodes per policy the 4-env batch evaluates two agents at once; the first scores exactly what it
    scores alone (its rows are the same fresh envs), the second is evaluated with its own policy, and the batch
    runs the 2 x 2 episodes' env steps."""
    t = sac_trainers[2]
    assert t.evaluator.policies == 2
    base = t.device_steps.init_agent(jax.random.PRNGKey(0))
    a, b = fixed_policy(base, 0.3), fixed_policy(base, -0.6)
    alone = t.evaluator.run(a, jax.random.PRNGKey(3))
    first, second = t.evaluator.run_many([a, b], jax.random.PRNGKey(3))
    assert {k: first[k] for k in alone if k != "eval_env_steps"} == {k: v for k, v in alone.items()
                                                                     if k != "eval_env_steps"}
    assert second["contact_force"] > 5 * first["contact_force"]  # u0 = -0.6 presses on the wall, 0.3 does not
    assert first["eval_env_steps"] == second["eval_env_steps"] == 2 * 2 * 60
    with pytest.raises(ValueError, match="1 to 2 agents"):
        t.evaluator.run_many([a, b, a], jax.random.PRNGKey(3))


def test_a_mopa_evaluation_steps_each_env_through_its_first_episode_only(tmp_path):
    """MoPA-SAC with the planner pool, 2 policies x 2 episodes in the 4-env batch: the env steps the evaluation
    runs are exactly its episodes' lengths (an env whose episode ended is idle, and plans nothing more), within
    the 1.25 x E x length budget."""
    cfg = resolve_config(TINY + ["--eval-episodes", "2", "--log-dir", str(tmp_path / "run")])
    t = train.Trainer(cfg)
    try:
        agent = t.device_steps.init_agent(jax.random.PRNGKey(1))
        results = t.evaluator.run_many([agent, agent], jax.random.PRNGKey(5))
    finally:
        t.close()
    lengths = sum(2 * r["episode_length"] for r in results)  # 2 episodes per policy
    assert results[0]["eval_env_steps"] == lengths <= 1.25 * lengths
    assert all(r["mp_fraction"] > 0 for r in results)  # the random policy plans


def test_an_evaluation_batch_of_its_own_size_holds_more_policies(tmp_path):
    """`--eval-envs 8` beside TINY's 4 training envs: a batch of 8 rows, two policies of 4 episodes each, the
    physics compiled for 8 envs (the README quick start's batch)."""
    cfg = resolve_config(TINY + ["--algo", "sac", "--eval-envs", "8", "--log-dir", str(tmp_path / "run")])
    t = train.Trainer(cfg, planner_pool=False)
    try:
        assert t.evaluator.num_envs == 8 and t.evaluator.policies == 2
        base = t.device_steps.init_agent(jax.random.PRNGKey(0))
        first, second = t.evaluator.run_many([fixed_policy(base, 0.3), fixed_policy(base, -0.6)],
                                             jax.random.PRNGKey(3))
    finally:
        t.close()
    assert first["eval_env_steps"] == 2 * 4 * 60 and first["episode_length"] == second["episode_length"] == 60.0
    assert second["contact_force"] > 5 * first["contact_force"]

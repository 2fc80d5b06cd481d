"""The semi-MDP transition of a planner option (paper Alg. 1, Sec. 3.2 and 3.4), pinned by hand.

Three planner options of 2D Reach go through the collector's own code (`rollout.route_decisions` ->
`receive_plans` -> `finish_step` once per waypoint, unjitted) with hand-made step results in place of the physics:
env 0 runs its 5 waypoints, env 1 is cut by the time limit at its 5th of 7 waypoints (truncated: not terminal,
it bootstraps), env 2 succeeds at its 4th of 6 (terminal). Every stored field is checked against hand values:
the action u, H, the return sum_k gamma^k r_k, the next observation (the step's final_obs, not the auto-reset
one), done, and the SAC target's bootstrap gamma^H (`agents.sac.smdp_target` on the stored transition); the same
for the reused sub-segments (`replay.reuse_segments`), each identified by its observations and recomputed; and
the run statistics that `programs.count_step` adds up (planner H, episodes, returns). Nothing compiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mopa_jax import envs, rollout
from mopa_jax.agents.sac import smdp_target
from mopa_jax.envs.base import EnvState
from mopa_jax.training.metrics import Counters
from mopa_jax.training.programs import RunStats, count_step
from mopa_jax.rollout import ACT, FOLLOW, WAIT, RolloutSpec
from mopa_jax.training.train_config import ALGORITHMS, resolve_config

GAMMA = 0.9
PATH_LEN = (5, 7, 6)  # waypoints planned per env
ENDS = (None, (4, "truncated"), (3, "success"))  # (0-based step, how) where an episode ends mid-path
H = (5, 5, 4)  # executed waypoints = the options' H
REWARDS = np.array([[0.3, -0.2, 0.5, 0.7, 0.11, 0.13, 0.17]] * 3) + np.array([[0.0], [0.01], [0.02]])
STEP = np.array([0.2, -0.05, 0.0, 0.0])  # each waypoint moves joint 0 by +0.2 rad and joint 1 by -0.05 rad
U = np.array([[0.9, -0.3, 0.0, 0.0], [-0.1, 0.8, 0.2, 0.0], [0.6, 0.0, 0.0, -0.55]])  # all beyond omega 0.5


@struct.dataclass
class _Data:
    qpos: jax.Array


def _obs(env, value) -> jax.Array:
    """(3, obs_size) observations, env e's filled with value[e] (or `value` for all)."""
    return jnp.broadcast_to(jnp.asarray(value, jnp.float32).reshape(-1, 1), (3, env.obs_size))


def _states(env, obs, final_obs, reward, done, truncated, success) -> EnvState:
    """A batch of 3 `EnvState`s holding only what the collector reads (no MJX data: the joints at 0)."""
    n = 3
    return EnvState(mjx_data=_Data(jnp.zeros((n, env.mj_model.nq), jnp.float32)), obs=obs, final_obs=final_obs,
                    reward=jnp.asarray(reward, jnp.float32), done=jnp.asarray(done), truncated=jnp.asarray(truncated),
                    success=jnp.asarray(success), step_count=jnp.zeros(n, jnp.int32),
                    time_limit=jnp.full((n,), env.horizon, jnp.int32), contact_force=jnp.zeros(n),
                    contact_overflow=jnp.zeros(n, bool), ctrl_state=jnp.zeros((n, env.dof)), reward_terms={},
                    key=jnp.zeros((n, 2), jnp.uint32))


def _hand_label(h: int) -> np.ndarray:
    """f^-1 of a segment of h waypoints (paper Eq. 1 inverted by hand; 2D Reach: dq_step 0.2, dq_mp 1.2, omega
    0.5): joint 0 moves 0.2 h rad (beyond dq_step for h >= 2: u = 0.5 + (0.2 h - 0.2) 0.5 / 1.0), joint 1
    -0.05 h rad (below dq_step for h < 4: u = 2.5 d, else -(0.5 + (0.05 h - 0.2) 0.5))."""
    d1 = 0.05 * h
    return np.array([0.5 + (0.2 * h - 0.2) * 0.5, -(2.5 * d1 if d1 < 0.2 else 0.5 + (d1 - 0.2) * 0.5), 0.0, 0.0])


# The keys of the finish steps (reuse draws): SEED + step. With 18 every env keeps 3 segments, one of them
# ending at the option's last waypoint (where env 1's time limit and env 2's success fall) and one starting at the
# decision's state; another key that keeps such segments serves as well.
SEED = 18


@pytest.fixture(scope="module")
def collected():
    return collect(SEED)


def collect(seed: int) -> dict:
    """The three options through the collector: {"spec", "outs": the StepOutput of every step, "stats": RunStats
    after them}; step k's key is PRNGKey(seed + k)."""
    env = envs.make("reach2d")
    mode = ALGORITHMS["mopa_sac"].mode.build(env, resolve_config(["--env", "reach2d"]).mode_options)
    spec = RolloutSpec(mode=mode, gamma=GAMMA, max_path_len=8, reuse_m=6)
    # Before the decision env e observes 100 e; after its k-th waypoint 100 e + k.
    base = 100.0 * np.arange(3)
    start = _states(env, _obs(env, base), _obs(env, base), np.zeros(3), np.zeros(3, bool), np.zeros(3, bool),
                    np.zeros(3, bool))
    rs = rollout.rollout_of(env, spec, start, jax.random.PRNGKey(0))
    rs, requests = rollout.route_decisions(env, spec, rs, jnp.asarray(U, jnp.float32))
    assert np.asarray(requests.mask).all() and (np.asarray(rs.mode) == WAIT).all()
    paths = np.zeros((3, spec.max_path_len + 1, env.dof), np.float32)
    for e, n in enumerate(PATH_LEN):
        paths[e, 1: n + 1] = np.arange(1, n + 1)[:, None] * STEP
    rs = rollout.receive_plans(rs, jnp.arange(3), jnp.asarray(paths), jnp.asarray(PATH_LEN))
    assert (np.asarray(rs.mode) == FOLLOW).all()

    stats = RunStats.of_counters(Counters(), {}, start_steps=0, updates_per_transition=1.0)
    outs = []
    for k in range(max(H)):
        done = np.array([end is not None and end[0] == k for end in ENDS])
        truncated = np.array([end is not None and end[0] == k and end[1] == "truncated" for end in ENDS])
        final_obs = _obs(env, base + k + 1)
        obs = jnp.where(done[:, None], -1.0, final_obs)  # an ended episode auto-resets: obs is the new one's
        stepped = _states(env, obs, final_obs, REWARDS[:, k], done, truncated, done & ~truncated)
        rs, out = rollout.finish_step(env, spec, rs, stepped, stepped, jax.random.PRNGKey(seed + k))
        stats = count_step(stats, out)
        outs.append(out)
    assert (np.asarray(rs.mode) == ACT).all()
    return {"spec": spec, "outs": outs, "stats": stats}


def _finished(outs, e: int):
    """The StepOutput in which env e's option was stored, and that step's index."""
    steps = [k for k, out in enumerate(outs) if bool(out.option_mask[e])]
    assert len(steps) == 1, steps
    return outs[steps[0]], steps[0]


@pytest.mark.parametrize("e", range(3))
def test_the_option_transition_holds_the_hand_values(collected, e):
    out, k = _finished(collected["outs"], e)
    h = H[e]
    assert k == h - 1
    opt = jax.tree.map(lambda x: np.asarray(x[e]), out.option)
    terminal = ENDS[e] is not None and ENDS[e][1] == "success"
    assert float(opt.steps) == h  # H = the executed waypoints, also when the episode ends mid-path
    np.testing.assert_allclose(opt.action, U[e], atol=1e-7)
    np.testing.assert_array_equal(opt.obs, np.full(18, 100.0 * e))
    np.testing.assert_array_equal(opt.next_obs, np.full(18, 100.0 * e + h))  # final_obs of the last waypoint
    ret = sum(GAMMA ** i * REWARDS[e, i] for i in range(h))
    assert float(opt.reward) == pytest.approx(ret, rel=1e-6)
    assert float(opt.done) == float(terminal)  # a time limit is not terminal: it bootstraps
    assert bool(out.option_planner[e])
    # The SAC target: scale R + gamma^H (1 - done) (min Q' - alpha log pi'), here min Q' = 2, log pi' = -1,
    # alpha 0.5, reward scale 3.
    y = float(smdp_target(opt.reward, opt.done, opt.steps, 2.0, -1.0, 0.5, GAMMA, 3.0))
    assert y == pytest.approx(3.0 * ret + (0.0 if terminal else GAMMA ** h * 2.5), rel=1e-6)


@pytest.mark.parametrize("e", range(3))
def test_the_reused_segments_hold_the_hand_values(collected, e):
    out, _ = _finished(collected["outs"], e)
    m = collected["spec"].reuse_m
    mask = np.asarray(out.reused_mask).reshape(3, m)
    seg = jax.tree.map(lambda x: np.asarray(x).reshape((3, m) + x.shape[1:])[e][mask[e]], out.reused)
    assert len(seg.reward) >= 2, "the key must keep some segments (pick another SEED if the draws change)"
    pairs = set()
    for i in range(len(seg.reward)):
        n, k = int(seg.obs[i][0] - 100 * e), int(seg.next_obs[i][0] - 100 * e)  # read back from the observations
        np.testing.assert_array_equal(seg.obs[i], np.full(18, 100.0 * e + n))
        np.testing.assert_array_equal(seg.next_obs[i], np.full(18, 100.0 * e + k))
        assert 0 <= n < k <= H[e] and (n, k) not in pairs
        pairs.add((n, k))
        assert 2 <= k - n <= 6  # shorter segments would be direct actions, longer ones beyond dq_mp: not kept
        assert float(seg.steps[i]) == k - n
        assert float(seg.reward[i]) == pytest.approx(sum(GAMMA ** (j - n) * REWARDS[e, j] for j in range(n, k)),
                                                     rel=1e-6)
        np.testing.assert_allclose(seg.action[i], _hand_label(k - n), atol=1e-6)
        # Done only for a segment ending at a success; a segment ending at the time limit bootstraps.
        terminal = ENDS[e] is not None and ENDS[e][1] == "success" and k == H[e]
        assert float(seg.done[i]) == float(terminal)
        y = float(smdp_target(seg.reward[i], seg.done[i], seg.steps[i], 2.0, -1.0, 0.5, GAMMA, 1.0))
        assert y == pytest.approx(float(seg.reward[i]) + (0.0 if terminal else GAMMA ** (k - n) * 2.5), rel=1e-6)
    assert any(k == H[e] for _, k in pairs) and any(n == 0 for n, _ in pairs), (
        f"SEED keeps no segment ending at the last waypoint or starting at the decision: {sorted(pairs)}")


def test_the_run_statistics_count_the_options(collected):
    stats, outs = collected["stats"], collected["outs"]
    reused = sum(int(np.sum(out.reused_mask)) for out in outs)
    assert int(stats.env_steps) == sum(H) and int(stats.transitions) == 3 + reused
    assert int(stats.planner_transitions) == 3 and int(stats.reused_transitions) == reused
    assert int(stats.planner_steps) == sum(H) and int(stats.planner_steps_max) == max(H)
    # Envs 1 (time limit) and 2 (success) ended their episodes; returns are undiscounted.
    assert int(stats.episodes) == 2 and int(stats.successes) == 1
    assert float(stats.episode_return_sum) == pytest.approx(REWARDS[1, :5].sum() + REWARDS[2, :4].sum(), rel=1e-6)

"""The trainer end to end on reach2d (real MJX, real OMPL pool) and the CLI's input checks."""

import contextlib
import csv
import dataclasses
import io
import json
import multiprocessing as mp
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mopa_jax.training import checkpoint as ckpt_lib
from mopa_jax.training import collect
from mopa_jax.training import evaluate
from mopa_jax.training import programs
from mopa_jax import replay as replay_lib
from mopa_jax.training import run_dir
from mopa_jax.training import status as status_lib
from mopa_jax.training import train
from mopa_jax.training.metrics import Counters
from mopa_jax.training.planner_link import TRAIN_ID_OFFSET, Lane, pack_plans
from mopa_jax.training.train_config import resolve_config
from tests.test_checkpoint import damage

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


def fresh_stats(trainer, transitions: int = 0):
    """The device `RunStats` of a run that has stored `transitions` (warm-up of 0 steps, one update each)."""
    return trainer.steps.init_stats(Counters(transitions=transitions), 0, 1.0)


def advance(trainer, rs, replay, key):
    """Training's advance (`collect.advance_and_store`) from fresh statistics: (rs, replay, step output)."""
    rs, replay, _, out = collect.advance_and_store(trainer.steps, rs, replay, fresh_stats(trainer), key)
    return rs, replay, out


def load_run(trainer, ckpt_dir: Path):
    """(agent, replay, meta) of the checkpoint in `ckpt_dir`, in the structure of `trainer`'s steps."""
    import jax

    steps = trainer.steps
    template = {train.AGENT_KEY: jax.eval_shape(steps.init_agent, jax.random.PRNGKey(0)),
                "replay": jax.eval_shape(steps.init_replay), "key": jax.random.PRNGKey(0)}
    restored = ckpt_lib.load(ckpt_dir, template)
    return restored["tree"][train.AGENT_KEY], restored["tree"]["replay"], restored["meta"]


@pytest.fixture(scope="module")
def trainer():
    """A MoPA-SAC trainer with the TINY shapes; its compiled steps are shared by the tests below."""
    t = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--log-dir", "unused"]))
    yield t
    t.close()


def test_trainers_of_the_same_shapes_share_their_compiled_steps(trainer):
    """A config that differs only in host-side settings reuses the trainer's jitted steps (traced once per
    process); one with other shapes gets its own steps, but the same env and physics step."""
    host_only = ["--seed", "7", "--start-steps", "10", "--eval-episodes", "8", "--planner-workers", "3"]
    other = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", *host_only, "--log-dir", "x"]),
                          planner_pool=False)
    assert other.steps is trainer.steps and other.steps.update is trainer.steps.update
    wider = train.Trainer(resolve_config(TINY + ["--algo", "mopa_sac", "--update-chunk", "8", "--log-dir", "x"]),
                          planner_pool=False)
    assert wider.steps is not trainer.steps and wider.steps.update is not trainer.steps.update
    assert wider.steps.env is trainer.steps.env and wider.steps.step_envs is trainer.steps.step_envs
    # Built first by a config whose host-only planner settings differ, the shared steps hold the same Env (a
    # preset's planner workers used to key the Env, so the order of the Trainers decided which one it was).
    assert programs._env_preset(other.config.preset) == programs._env_preset(trainer.config.preset)
    assert other.config.preset != trainer.config.preset
    # ... and the same compiled reset (`rollout.compile_reset`) under its rollout zeros.
    assert wider.steps.init_rollout.args[0] is trainer.steps.init_rollout.args[0]


def test_init_rollout_is_the_compiled_reset_and_the_rollout_zeros(trainer):
    """`DeviceSteps.init_rollout` splits the key as `rollout.init_rollout` does: the same fresh envs and key."""
    import jax

    from mopa_jax.rollout import init_rollout

    key = jax.random.PRNGKey(5)
    rs = trainer.steps.init_rollout(key)
    rs_key, reset_key = jax.random.split(key)
    reset = trainer.steps.init_rollout.args[0]
    np.testing.assert_array_equal(rs.key, rs_key)
    np.testing.assert_array_equal(rs.env.obs, reset(jax.random.split(reset_key, 4)).obs)
    assert not np.allclose(rs.env.obs, trainer.steps.init_rollout(jax.random.PRNGKey(6)).env.obs)
    ref = jax.eval_shape(lambda k: init_rollout(trainer.steps.env, trainer.steps.spec, k, 4), key)
    assert jax.tree.structure(rs) == jax.tree.structure(ref)
    assert [(a.shape, a.dtype) for a in jax.tree.leaves(rs)] == [(a.shape, a.dtype) for a in jax.tree.leaves(ref)]
    assert (np.asarray(rs.mode) == 0).all() and (np.asarray(rs.path_len) == 1).all()


def _env0(tree):
    """Env 0's slice of a batched pytree (e.g. its MJX data)."""
    import jax

    return jax.tree.map(lambda x: x[0], tree)


def _joints(obs):
    """reach2d's joint angles (4,) from an observation (cos q, sin q first)."""
    import numpy as np

    obs = np.asarray(obs)
    return np.arctan2(obs[4:8], obs[0:4])


def test_a_planned_path_becomes_one_smdp_transition_plus_reused_segments(trainer):
    """Install a 6-waypoint path by hand and check the stored option and reused segments against the env's
    own per-step rewards and observations (`env._reward` / `env._observe` on the env's state after each step)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.action_space import inverse_rescale_action
    from mopa_jax.rollout import FOLLOW, WAIT

    env, gamma = trainer.steps.env, trainer.steps.spec.gamma
    key = jax.random.PRNGKey(3)
    rs = trainer.steps.init_rollout(key)
    params = trainer.steps.networks.init_policy(key)
    # Force env 0 to the planner branch with a large action, the others direct.
    rs, req = collect.decide(trainer.steps, rs, params, key, random_actions=True)
    rs = rs.replace(mode=rs.mode.at[0].set(WAIT), from_planner=rs.from_planner.at[0].set(True),
                    option_action=rs.option_action.at[0].set(jnp.full((4,), 0.9)))
    q0 = np.asarray(rs.path[0, 0])
    n_way = 6
    path = np.zeros((4, trainer.steps.spec.max_path_len + 1, 4), np.float32)
    path[0, : n_way + 1] = q0 + np.linspace(0, 1, n_way + 1)[:, None] * np.array([0.0, 0.0, 0.0, 0.5])
    rs = trainer.steps.receive(rs, jnp.array([0, 4, 4, 4]), jnp.asarray(path), jnp.array([n_way, 1, 1, 1]))
    assert int(rs.mode[0]) == FOLLOW
    replay = replay_lib.init(trainer.steps.buffer)
    outs, own_rewards, own_obs = [], [], [np.asarray(rs.env.obs[0])]
    for k in range(n_way):
        rs, replay, out = advance(trainer, rs, replay, jax.random.fold_in(key, k))
        outs.append(out)
        data = _env0(rs.env.mjx_data)  # no episode ends in these 6 steps: the state after the step
        own_rewards.append(float(env._reward(data)[0]))
        own_obs.append(np.asarray(env._observe(data)))
    assert all(not bool(o.option_mask[0]) for o in outs[:-1])
    last = outs[-1]
    assert bool(last.option_mask[0])
    assert float(last.option.steps[0]) == n_way
    expected = sum(gamma ** k * r for k, r in enumerate(own_rewards))
    np.testing.assert_allclose(float(last.option.reward[0]), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(last.option.next_obs[0]), own_obs[-1], atol=1e-6)
    assert float(last.option.done[0]) == 0.0 and not bool(last.episodes.mask[0])
    np.testing.assert_allclose(np.asarray(last.option.action[0]), 0.9)
    # The original's plan following (q_des carries over, rollout.plan_follow_target): the wrist ends within
    # 0.01 rad of the path's end after 6 steps of 0.083 rad (reach2d's servo does ~87% of a step in one env step).
    np.testing.assert_allclose(_joints(own_obs[-1]), path[0, n_way], atol=0.01)
    # Reused sub-segments come only from env 0 (the planner path), each with 1 <= H <= 6.
    m = trainer.steps.spec.reused_per_path
    mask = np.asarray(last.reused_mask).reshape(4, m)
    assert mask[0].any() and not mask[1:].any()
    reused = jax.tree.map(lambda x: np.asarray(x).reshape((4, m) + x.shape[1:])[0][mask[0]], last.reused)
    for obs, next_obs, action, reward, steps in zip(reused.obs, reused.next_obs, reused.action, reused.reward,
                                                    reused.steps):
        # Segment (n, k): its observations are the env's after n and k waypoints.
        n = next(i for i, o in enumerate(own_obs) if np.array_equal(o, obs))
        k = next(i for i, o in enumerate(own_obs) if np.array_equal(o, next_obs))
        assert 0 <= n < k <= n_way and steps == k - n
        np.testing.assert_allclose(_joints(obs), path[0, n], atol=0.01)  # the arm was at waypoint n
        np.testing.assert_allclose(reward, sum(gamma ** (i - n) * own_rewards[i] for i in range(n, k)), rtol=1e-5)
        np.testing.assert_allclose(action, inverse_rescale_action(path[0, k] - path[0, n], trainer.steps.spec.space),
                                   atol=1e-5)
    # The replay holds what the steps stored (`advance` stores into the replay it is given; each call counted
    # its own transitions from fresh statistics): every option and reused segment of the 6 steps.
    assert int(replay.size) == sum(int(np.sum(o.option_mask)) + int(np.sum(o.reused_mask)) for o in outs) > 0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _children() -> set[int]:
    return {p.pid for p in mp.active_children()}


def placed_like_the_trainer(trainer, rs):
    """`rs` with the trainer's rollout shardings: a hand-edited state must not make the jitted steps compile
    again for other input shardings (the physics step is the costly one)."""
    import jax

    ref = trainer.steps.init_rollout(jax.random.PRNGKey(0))
    return jax.device_put(rs, jax.tree.map(lambda x: x.sharding, ref))


def _all_holding(trainer, rs, step_count=None):
    """Every env about to execute a one-waypoint direct hold of its joints (optionally at `step_count`)."""
    import jax.numpy as jnp

    from mopa_jax.rollout import FOLLOW

    n = rs.mode.shape[0]
    q = rs.env.mjx_data.qpos[:, trainer.steps.env.robot_qpos_ids]
    env = rs.env if step_count is None else rs.env.replace(step_count=jnp.full((n,), step_count, jnp.int32))
    rs = rs.replace(env=env, mode=jnp.full((n,), FOLLOW, jnp.int32), path=rs.path.at[:, 0].set(q).at[:, 1].set(q),
                    path_len=jnp.ones((n,), jnp.int32), path_pos=jnp.zeros((n,), jnp.int32),
                    from_planner=jnp.zeros((n,), bool), option_obs=rs.env.obs,
                    option_action=jnp.zeros_like(rs.option_action))
    return placed_like_the_trainer(trainer, rs)


def test_contact_budget_overflows_are_counted_for_stepping_envs_only(trainer):
    """`StepOutput.contact_overflow` (the metrics column `contact_overflow_steps`) counts the stepping envs
    whose step reported a full contact budget (`EnvState.contact_overflow`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.rollout import WAIT

    key = jax.random.PRNGKey(6)
    rs = _all_holding(trainer, trainer.steps.init_rollout(key))
    rs = placed_like_the_trainer(trainer, rs.replace(mode=rs.mode.at[3].set(WAIT)))  # env 3 waits for a plan
    target, stepping, q_ref = trainer.steps.step_targets(rs)
    assert np.asarray(stepping).tolist() == [True, True, True, False]
    env_state, stepped = trainer.steps.step_envs(rs.env, target, stepping, q_ref)
    stepped = stepped.replace(contact_overflow=jnp.array([True, False, True, True]))
    _, _, stats, out = trainer.steps.finish_and_store(rs, replay_lib.init(trainer.steps.buffer), fresh_stats(trainer),
                                                      env_state, stepped, key)
    assert int(out.contact_overflow) == 2
    # ... and the device statistics count them with the step's env steps.
    assert int(stats.contact_overflow_steps) == 2 and int(stats.env_steps) == 3


def test_time_limit_truncation_bootstraps_unless_timeout_terminal(trainer):
    """An option that ends at the horizon is stored with done = 0 (bootstrapped); `--timeout-terminal` stores
    done = 1 (the original's quirk)."""
    import dataclasses
    import functools

    import jax
    import numpy as np

    from mopa_jax.agents.sac import smdp_target
    from mopa_jax.rollout import finish_step

    key = jax.random.PRNGKey(5)
    rs = _all_holding(trainer, trainer.steps.init_rollout(key), step_count=trainer.steps.env.horizon - 1)
    target, stepping, q_ref = trainer.steps.step_targets(rs)
    env_state, stepped = trainer.steps.step_envs(rs.env, target, stepping, q_ref)
    assert np.all(np.asarray(stepped.done)) and np.all(np.asarray(stepped.truncated))
    assert not np.any(np.asarray(stepped.success))
    _, _, _, out = trainer.steps.finish_and_store(rs, replay_lib.init(trainer.steps.buffer), fresh_stats(trainer),
                                                  env_state, stepped, key)
    assert np.all(np.asarray(out.option_mask)) and np.all(np.asarray(out.episodes.mask))
    np.testing.assert_array_equal(np.asarray(out.option.done), 0.0)
    np.testing.assert_array_equal(np.asarray(out.option.steps), 1.0)
    np.testing.assert_allclose(np.asarray(out.option.next_obs), np.asarray(stepped.final_obs))
    # Bootstrapped: the SAC target keeps gamma^H (min Q' - alpha log pi') (here min Q' - ... = 2).
    y = smdp_target(out.option.reward, out.option.done, out.option.steps, 2.0, 0.0, 1.0, 0.99, 0.5)
    np.testing.assert_allclose(np.asarray(y), 0.5 * np.asarray(out.option.reward) + 0.99 * 2.0, rtol=1e-6)

    terminal = train.Trainer(resolve_config(TINY + ["--timeout-terminal", "--log-dir", "unused"]), planner_pool=False)
    assert terminal.steps.spec.timeout_terminal
    # The same bookkeeping with the flag (reuse off: a smaller program to compile; no planner path here).
    spec = dataclasses.replace(trainer.steps.spec, timeout_terminal=terminal.steps.spec.timeout_terminal, reuse_m=0)
    _, out_t = jax.jit(functools.partial(finish_step, trainer.steps.env, spec))(rs, env_state, stepped, key)
    np.testing.assert_array_equal(np.asarray(out_t.option.done), 1.0)
    np.testing.assert_allclose(np.asarray(out_t.option.reward), np.asarray(out.option.reward))


def test_failed_and_too_long_plans_through_the_delivery_path(trainer):
    """A failed plan (a real planner answer) and a plan longer than the path buffer, delivered by the
    trainer's `PlannerLink.deliver`: the failure is stored as one H = 1 transition of the policy's u that held
    the arm, with the env's own reward; the long plan runs (the buffer is the horizon: the time limit would end
    it first) and is counted. With a buffer shorter than the horizon it fails instead (`pack_plans`)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mopa_jax.planner import MotionPlanner
    from mopa_jax.planner.planner import PlanResult, PlanStatus
    from mopa_jax.rollout import FOLLOW, WAIT

    env = trainer.steps.env
    key = jax.random.PRNGKey(8)
    rs = trainer.steps.init_rollout(key)
    u = jnp.array([[0.95, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -0.9]] + [[0.0] * 4] * 2)
    rs = _all_holding(trainer, rs).replace(
        mode=jnp.array([WAIT, WAIT, FOLLOW, FOLLOW]), from_planner=jnp.array([True, True, False, False]),
        option_action=u)
    qpos = np.asarray(rs.env.mjx_data.qpos, np.float64)
    q = qpos[:, env.robot_qpos_ids]
    # Env 0: joint0 +0.4 rad puts the stretched arm through the wall; the naive planner fails that goal.
    failed = MotionPlanner(env.planner_spec(), invalid_target="naive").plan(qpos[0], q[0] + [0.4, 0, 0, 0])
    assert failed.status is PlanStatus.FAILED
    # Env 1: a (made-up) plan of more waypoints than the buffer (= the 60-step horizon) holds.
    length = trainer.steps.spec.max_path_len
    assert length == env.horizon == 60
    long_path = q[1] + np.linspace(0.0, 1.0, length + 3)[:, None] * np.array([0.0, 0.0, 0.0, -0.3])
    too_long = PlanResult(path=long_path, status=PlanStatus.PLANNED, goal=long_path[-1])
    waiting = {(0, -1), (1, -2)}
    trainer.link.stash.update({(0, -1): failed, (1, -2): too_long})
    counters = Counters()
    rs = trainer.link.deliver(Lane(TRAIN_ID_OFFSET, waiting), rs, counters, block=False)
    assert not waiting and not trainer.link.stash
    assert counters.plan_status == {"failed": 1, "planned": 1} and counters.plans_too_long == 1
    assert np.asarray(rs.mode).tolist() == [FOLLOW] * 4 and np.asarray(rs.path_len).tolist() == [1, length, 1, 1]
    np.testing.assert_allclose(np.asarray(rs.path[1]), long_path[: length + 1], atol=1e-6)
    rs1, _, out = advance(trainer, rs, replay_lib.init(trainer.steps.buffer), key)
    assert np.asarray(out.option_mask).tolist() == [True, False, True, True]
    assert not np.any(np.asarray(out.reused_mask))
    assert float(out.option.steps[0]) == 1.0 and int(out.stored_planner) == 1
    np.testing.assert_allclose(np.asarray(out.option.action[0]), np.asarray(u[0]))
    data = jax.tree.map(lambda x: x[0], rs1.env.mjx_data)
    np.testing.assert_allclose(float(out.option.reward[0]), float(env._reward(data)[0]), rtol=1e-6)
    # The hold: the arm stays where it was (it starts at rest).
    np.testing.assert_allclose(np.asarray(data.qpos)[env.robot_qpos_ids], q[0], atol=0.01)
    np.testing.assert_allclose(np.asarray(out.option.next_obs[0]), np.asarray(env._observe(data)), atol=1e-6)
    assert float(out.option.done[0]) == 0.0

    # A buffer of 8 waypoints in 60-step episodes would cut the plan inside the episode: it fails (the hold).
    ids, paths, lens, statuses, n_long = pack_plans([(1, too_long), (0, failed)], 4, 8, 60, env.dof)
    assert ids.tolist() == [1, 0, 4, 4] and lens.tolist() == [0, 0, 1, 1]
    assert statuses == {"failed": 2} and n_long == 1
    np.testing.assert_allclose(paths[0, :2], long_path[[0, 0]], atol=1e-6)
    assert not np.any(paths[0, 2:])


@pytest.fixture(scope="module")
def mopa_run(tmp_path_factory, trainer):
    """An 800-step MoPA-SAC run in two parts, the fault injection of issue 21.

    Part 1 (the Trainer, real pool): at the first eval row (step 400) its planner worker is SIGKILLed; once
    the pool has started the replacement, Ctrl-C (SIGINT) stops the run. Part 2: `--log-dir DIR --resume`
    and nothing else finishes it from the checkpoint. 800 steps: two eval rows. The warm-up is 100 transitions:
    by step 400 a run has stored about 230 (seed 0: 234 on 2026-12-16), but the count follows the plans'
    lengths, which follow the planner's timing, and TINY's 200 left a CI run without any update before the
    interrupt. A status line is due every loop iteration (`--status-interval-s 0.001`, host-only: the same
    compiled steps); both parts' stdout is kept. Returns what the tests below check.
    """
    base = tmp_path_factory.mktemp("mopa")
    log_dir = base / "run"
    with _cwd(base):  # `--log-dir run`, relative, as a user types it: part 1's saves and Ctrl-C checkpoint
        config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "mopa_sac", "--total-steps", "800",
                                                                "--start-steps", "100", "--status-interval-s",
                                                                "0.001", "--log-dir", "run"]))
    assert config.log_dir == str(log_dir)
    before = _children()  # the module's `trainer` fixture's worker
    part1 = train.Trainer(config)
    seen, stop, events = set(part1.pool.worker_pids), threading.Event(), []

    def kill_a_worker_then_interrupt():
        while not stop.is_set() and not (log_dir / "metrics.csv").exists():  # past the compiles, one row logged
            stop.wait(0.05)
        if stop.is_set():
            return
        victim = part1.pool.worker_pids[0]
        os.kill(victim, signal.SIGKILL)
        events.append(("killed", victim))
        while not stop.is_set() and part1.pool.num_restarts < 1:
            stop.wait(0.02)
        seen.update(part1.pool.worker_pids)
        if stop.is_set():  # the run ended first: no Ctrl-C for pytest itself
            return
        part1.pool.wait_ready(timeout=120)  # the replacement plans again
        events.append(("restarted", tuple(part1.pool.worker_pids)))
        if not stop.is_set():
            os.kill(os.getpid(), signal.SIGINT)

    watcher = threading.Thread(target=kill_a_worker_then_interrupt, daemon=True)
    watcher.start()
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            part1.run()
    finally:
        stop.set()
        watcher.join()
        part1.close()
    sac, replay, meta = load_run(trainer, log_dir / "checkpoint")
    interrupted = {"events": events, "stderr": err.getvalue(), "left_behind": _children() - before,
                   "alive": {pid for pid in seen if _alive(pid)}, "metrics": (log_dir / "metrics.csv").read_text(),
                   "meta": meta, "replay_size": int(replay.size), "agent_step": int(sac.step),
                   "stdout": out.getvalue()}
    err, out = io.StringIO(), io.StringIO()
    # The resume from another working directory, the run's folder relative to it.
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), _cwd(base.parent):
        rc = train.main(["--log-dir", f"{base.name}/run", "--resume"])
    sac, replay, meta = load_run(trainer, log_dir / "checkpoint")
    resumed = {"rc": rc, "stderr": err.getvalue(), "left_behind": _children() - before, "meta": meta,
               "replay_size": int(replay.size), "agent_step": int(sac.step), "stdout": out.getvalue()}
    return log_dir, interrupted, resumed


def test_mopa_sac_tiny_run_uses_the_planner_and_stores_both_kinds(mopa_run, trainer):
    log_dir, _, resumed = mopa_run
    assert resumed["rc"] == 0, resumed["stderr"]
    rows = _rows(log_dir)
    assert len(rows) == 2 and int(rows[-1]["env_steps"]) >= 800
    last = rows[-1]
    assert int(last["plans"]) > 0, "the planner pool was never called"
    planner = int(last["planner_transitions"])
    assert 0 < planner < int(last["transitions"]), "need both direct and planner transitions"
    assert int(last["reused_transitions"]) > 0
    assert int(last["updates"]) > 0
    assert int(last["plan_too_long"]) >= 0  # counted (60-step episodes: some 1.2-rad plans are longer)
    assert 0 <= int(last["contact_overflow_steps"]) <= int(last["env_steps"])
    for key in ("success_rate", "return", "contact_force", "mp_fraction", "critic_loss"):
        assert rows[-1][key] not in ("", "nan"), key
    # The learning diagnostics: the three kinds of stored transitions, the planner options' H, the critics' Q;
    # reach2d's shaping is <= 0, so its Q bound before any success is 0 (config.json's derived section).
    kinds = int(last["direct_transitions"]) + planner + int(last["reused_transitions"])
    assert int(last["direct_transitions"]) > 0 and kinds == int(last["transitions"])
    assert 0.0 <= float(last["direct_fraction"]) <= 1.0
    assert 1.0 <= float(last["planner_h_mean"]) <= float(last["planner_h_max"]) <= 60
    assert np.isfinite(float(last["q_mean"])) and np.isfinite(float(last["target_q_mean"]))
    assert json.loads((log_dir / "config.json").read_text())["derived"] == {"max_step_reward": 0.0, "q_bound": 0.0}
    assert (log_dir / "checkpoint" / "meta.json").exists()
    assert (log_dir / "config.json").exists()
    assert any((log_dir / "tb").iterdir())
    # Only the module fixture's own pool may still be alive: the run's pool is gone.
    left = {p.pid for p in mp.active_children()} - set(trainer.pool.worker_pids)
    assert not left, f"planner workers left behind: {left}"


TIMING_COLUMNS = {"wall_s", "steps_per_s", "decisions_per_s"} | {f"time_{p}" for p in status_lib.PHASES + ("other",)}


def _run_rows(log_dir: Path, flags: list[str]) -> list[dict]:
    """metrics.csv of a 1,200-step TINY MoPA-SAC run (its own pool of 2 planner workers), timing columns left out."""
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "mopa_sac", "--total-steps", "1200",
                                                            "--planner-workers", "2", "--log-dir", str(log_dir),
                                                            *flags]))
    t = train.Trainer(config)
    try:
        t.run()
    finally:
        t.close()
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in _rows(log_dir)]


def test_the_same_seed_gives_the_same_run(tmp_path, trainer):
    """Two MoPA-SAC runs of one seed in the reproducible mode (the default on the CPU) write the same metrics.csv but
    for its timing columns: every plan is installed at the iteration that asked for it, and the planner's answers
    do not depend on which worker gives them or when. Fast mode (--no-reproducible) installed plans as they
    finished: two runs differed from the first row on (2026-12-24: 401 vs 403 env steps at the first eval)."""
    assert trainer.config.is_reproducible  # JAX runs on the CPU here
    first = _run_rows(tmp_path / "a", [])
    again = _run_rows(tmp_path / "b", [])
    assert len(first) == 3 and [int(r["env_steps"]) for r in first] == [400, 800, 1200]  # 4 envs step every iteration
    assert int(first[-1]["plan_planned"]) > 0 and int(first[-1]["updates"]) > 0
    for row, (a, b) in enumerate(zip(first, again)):
        assert a == b, (row, {k: (a[k], b[k]) for k in a if a[k] != b[k]})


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


def test_status_lines_report_the_run_from_the_first_iteration_on(mopa_run):
    """With --no-progress the status lines go to stdout, one per loop iteration here, the first before the
    first eval (right after the compiles), their env step counts growing; the resume goes on printing them
    from its checkpoint's step (the interval is part of the saved config)."""
    _, interrupted, resumed = mopa_run
    first = _status_steps(interrupted["stdout"], 800)
    assert len(first) >= 20 and 0 < first[0] <= 4 and first[-1] >= 400  # 4 envs: at most 4 steps an iteration
    assert all(a <= b for a, b in zip(first, first[1:])) and first[-1] > first[0]
    assert "planner " in interrupted["stdout"]  # MoPA-SAC: the planner's share and plans/s
    assert " H " in interrupted["stdout"] and "(bound 0.0)" in interrupted["stdout"]  # planner H, Q vs its bound
    steps = interrupted["meta"]["counters"]["env_steps"]
    second = _status_steps(resumed["stdout"], 800)
    assert steps < second[0] <= steps + 4 and second[-1] >= 800
    assert all(a <= b for a, b in zip(second, second[1:]))


def test_killed_worker_and_ctrl_c_then_resume_from_the_log_dir_alone(mopa_run):
    log_dir, interrupted, resumed = mopa_run
    kinds = [kind for kind, _ in interrupted["events"]]
    assert kinds == ["killed", "restarted"], interrupted["events"]
    assert interrupted["events"][0][1] not in interrupted["events"][1][1], "the killed worker was replaced"
    # Both exits leave no worker behind: the killed one, its replacement, the resumed run's.
    assert not interrupted["alive"] and not interrupted["left_behind"], interrupted
    assert not resumed["left_behind"], resumed
    # Ctrl-C stopped the run short of its 800 steps, after the first eval row, with a checkpoint.
    before = interrupted["meta"]["counters"]
    assert 400 <= before["env_steps"] < 800
    assert f"interrupted at env step {before['env_steps']}; checkpoint saved" in interrupted["stderr"]
    assert f"resuming mopa_sac on reach2d at env step {before['env_steps']} of 800 " in resumed["stderr"]
    assert interrupted["metrics"].count("\n") == 2  # header + the row at step 400
    # The resume went on from the checkpoint: the same rows plus one appended, at the run's total.
    text = (log_dir / "metrics.csv").read_text()
    assert text.startswith(interrupted["metrics"]) and text.count("\n") == 3
    rows = _rows(log_dir)
    assert int(rows[-1]["env_steps"]) >= 800 and float(rows[-1]["wall_s"]) > float(rows[0]["wall_s"])
    after = resumed["meta"]["counters"]
    assert after["env_steps"] >= 800 and after["transitions"] > before["transitions"]
    assert after["updates"] > before["updates"] > 0
    # The replay and the agent were restored, not rebuilt: the replay holds every stored transition and the
    # agent's own update count matches the run's.
    capacity = 20000
    assert interrupted["replay_size"] == min(capacity, before["transitions"])
    assert resumed["replay_size"] == min(capacity, after["transitions"])
    assert interrupted["agent_step"] == before["updates"] and resumed["agent_step"] == after["updates"]
    config = json.loads((log_dir / "config.json").read_text())
    assert config["total_steps"] == 800 and config["resume"] is False and config["num_envs"] == 4


def test_best_keeps_the_first_of_the_best_evaluations_across_the_resume(mopa_run):
    """`best/` holds the agent of the run's first best evaluation; the resumed part knows the best of part 1 (else
    its own first row would replace it)."""
    log_dir, _, _ = mopa_run
    rows = _rows(log_dir)
    top = max(float(r["success_rate"]) for r in rows)
    first = next(r for r in rows if float(r["success_rate"]) == top)
    best = ckpt_lib.read_meta(log_dir / train.BEST_DIR)["best"]
    assert best["env_steps"] == int(first["env_steps"]) and best["success_rate"] == pytest.approx(top, abs=1e-4)


def test_best_is_saved_when_an_evaluation_beats_every_earlier_one(tmp_path):
    """Evaluations scripted to 0.0, 0.25, 0.5, 0.5: `best/` is the agent of the third (a tie keeps the earlier one),
    loadable on its own, with fewer updates than the final agent."""
    import jax

    # TINY's compiled shapes; warm-up, total and eval interval are data and host settings: 4 evals in 200 env steps.
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "sac", "--total-steps", "200", "--eval-interval",
                                                            "50", "--start-steps", "50",
                                                            "--log-dir", str(tmp_path / "run")]))
    trainer = train.Trainer(config)
    scripted = iter([0.0, 0.25, 0.5, 0.5])
    metrics = {"return": 0.0, "contact_force": 0.0, "episode_length": 60.0, "mp_fraction": 0.0,
               "eval_contact_overflow_steps": 0}
    trainer.evaluator.run_many = lambda agents, key, on_step=None: [{"success_rate": next(scripted), **metrics}
                                                                    for _ in agents]
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = _rows(tmp_path / "run")
    assert [float(r["success_rate"]) for r in rows] == [0.0, 0.25, 0.5, 0.5]
    meta = ckpt_lib.read_meta(tmp_path / "run" / train.BEST_DIR)
    assert meta["best"] == {"env_steps": int(rows[2]["env_steps"]), "success_rate": 0.5}
    assert meta["counters"]["env_steps"] == int(rows[2]["env_steps"])
    best, _ = evaluate.load_agent(trainer.steps, tmp_path / "run" / train.BEST_DIR)
    final, _ = evaluate.load_agent(trainer.steps, tmp_path / "run" / "checkpoint")
    assert 0 < int(jax.device_get(best.step)) < int(jax.device_get(final.step))
    assert evaluate.find_run(tmp_path / "run" / train.BEST_DIR) == (tmp_path / "run", tmp_path / "run" / "best")
    # best/ keeps its last two agents too (0.5 and 0.25); with the newest damaged, evaluate takes the other, in a line.
    kept = ckpt_lib.list_checkpoints(tmp_path / "run" / train.BEST_DIR)
    assert [m["best"]["success_rate"] for _, m in kept] == [0.5, 0.25]
    damage(kept[0][0], "no_metadata")
    lines = []
    older, meta = evaluate.load_agent(trainer.steps, tmp_path / "run" / train.BEST_DIR, log=lines.append)
    assert meta["best"] == {"env_steps": int(rows[1]["env_steps"]), "success_rate": 0.25}
    assert 0 < int(jax.device_get(older.step)) < int(jax.device_get(best.step))
    assert lines == [f"warning: evaluate: skipped the checkpoint of env step {rows[2]['env_steps']}: cannot read "
                     f"{kept[0][0]}: file _METADATA is missing; evaluating the previous checkpoint {kept[1][0]} "
                     f"(env step {rows[1]['env_steps']}) ({int(rows[2]['env_steps']) - int(rows[1]['env_steps'])} "
                     f"env steps older)"]


def test_evaluation_points_wait_for_a_full_batch_and_keep_their_own_counters(tmp_path):
    """Two episodes per evaluation in TINY's 4-env batch: two points a batch. The four points of a 200-step run are
    evaluated two at a time, after the second and the fourth; each row holds its point's env steps, and `best/` the
    agent and counters of the third point (scripted 0.0, 0.25, 0.5, 0.5), not of the fourth it was evaluated with."""
    import jax

    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--algo", "sac", "--total-steps", "200", "--eval-interval",
                                                            "50", "--start-steps", "50", "--eval-episodes", "2",
                                                            "--log-dir", str(tmp_path / "run")]))
    trainer = train.Trainer(config)
    assert trainer.evaluator.policies == 2
    scripted, batches = iter([0.0, 0.25, 0.5, 0.5]), []
    metrics = {"return": 0.0, "contact_force": 0.0, "episode_length": 60.0, "mp_fraction": 0.0,
               "eval_contact_overflow_steps": 0, "eval_env_steps": 240}

    def run_many(agents, key, on_step=None):
        batches.append([int(jax.device_get(a.step)) for a in agents])
        return [{"success_rate": next(scripted), **metrics} for _ in agents]

    trainer.evaluator.run_many = run_many
    try:
        trainer.run()
    finally:
        trainer.close()
    rows = _rows(tmp_path / "run")
    assert [int(r["env_steps"]) for r in rows] == [52, 100, 152, 200]  # 4 envs a step: the first step past 50 ...
    assert [len(b) for b in batches] == [2, 2] and batches[0][0] < batches[0][1] < batches[1][0] < batches[1][1]
    meta = ckpt_lib.read_meta(tmp_path / "run" / train.BEST_DIR)
    assert meta["best"] == {"env_steps": 152, "success_rate": 0.5} and meta["counters"]["env_steps"] == 152
    best, _ = evaluate.load_agent(trainer.steps, tmp_path / "run" / train.BEST_DIR)
    assert int(jax.device_get(best.step)) == batches[1][0]
    assert float(rows[0]["time_eval"]) == 0.0 and "time_other" in rows[0]  # no evaluation ran in the first window


@pytest.mark.parametrize("algo, per_call, reads_per_iteration", [("mopa_sac", 1, 1), ("sac", 1, 0), ("sac", 4, 0)])
def test_an_iteration_reads_the_device_once_with_a_planner_and_never_without(algo, per_call, reads_per_iteration,
                                                                             tmp_path, monkeypatch):
    """Device-to-host reads over 12 loop iterations (the loop's `Trainer._step`: warm-up, stores and update
    chunks included; SAC also as 3 calls of 4 iterations, `--iterations-per-call 4`). Explicit reads
    (`jax.device_get`) are counted, and so are implicit ones: every fetch of a device array's value outside them
    (`bool`, `int`, `float`, `.item()`, `.tolist()` of a `jax.Array` go through `ArrayImpl._value`; on an
    accelerator `jax.transfer_guard_device_to_host("disallow")` also refuses them, on the CPU it sees none). A
    MoPA-SAC iteration reads once, the planner requests (the "finite" flag rides along), a SAC iteration never
    (after two calls that trace the steps);
    the device statistics read afterwards hold the iterations' env steps (the host's own count), stores and
    updates, the same in one call as one by one."""
    import jax
    from jax._src import array as jax_array

    config = resolve_config(TINY + ["--algo", algo, "--start-steps", "8", "--iterations-per-call", str(per_call),
                                    "--log-dir", str(tmp_path / "run")])
    trainer = train.Trainer(config)
    explicit, implicit, inside = [], [], []
    device_get, value = jax.device_get, jax_array.ArrayImpl._value

    def counted_device_get(tree):
        explicit.append(len(jax.tree.leaves(tree)))
        inside.append(True)
        try:
            return device_get(tree)
        finally:
            inside.pop()

    def counted_value(array):
        if not inside and array._npy_value is None:  # a fetch from the device, not the cached copy
            implicit.append(array.shape)
        return value.fget(array)

    try:
        ckpt_dir = tmp_path / "run" / "checkpoint"
        # Two calls on a state of their own first: tracing reads the constants the steps close over (the MJX model),
        # and a fresh state's types differ from a stepped one's (the second call traces again).
        warm, warm_log = trainer.start(ckpt_dir)
        for _ in range(2):
            warm, _ = trainer._step(warm, warm_log, ckpt_dir)
        state, log = trainer.start(ckpt_dir)
        stepped = 0
        monkeypatch.setattr(jax, "device_get", counted_device_get)
        monkeypatch.setattr(jax_array.ArrayImpl, "_value", property(counted_value))
        with jax.transfer_guard_device_to_host("disallow"):
            for _ in range(12 // per_call):
                state, n = trainer._step(state, log, ckpt_dir)
                stepped += n
            jax.block_until_ready(state)
        monkeypatch.undo()
        assert not implicit, implicit
        assert len(explicit) == 12 * reads_per_iteration, explicit
        trainer.read(ckpt_dir, state, log)
    finally:
        trainer.close()
    c = log.counters
    assert c.env_steps == stepped and bool(log.finite)
    if algo == "sac":  # 4 one-step options an iteration; debt from the 2nd (8 stored): 44 = one chunk of 32 + 12
        assert (stepped, c.transitions, c.updates, c.update_debt) == (48, 48, 32, 12.0)
        assert c.plans == 0
    else:  # plans came back (the upload) and were installed: at once in the reproducible mode (the CPU default),
        # so every env steps every iteration; in the fast mode envs waiting for a plan do not step
        assert (stepped == 48 if config.is_reproducible else 0 < stepped < 48) and c.plans > 0
        assert c.updates % 32 == 0
        assert c.updates + c.update_debt <= c.transitions


def test_sac_baseline_never_plans(tmp_path, capsys):
    log_dir = tmp_path / "sac"
    with _cwd(tmp_path):  # a relative --log-dir: the final checkpoint is saved there too
        rc = train.main(TINY + ["--algo", "sac", "--total-steps", "400", "--log-dir", "sac"])
    assert rc == 0, capsys.readouterr().err
    assert ckpt_lib.read_meta(log_dir / "checkpoint")["counters"]["env_steps"] == 400
    # The default 60 s interval still prints the first status line (after the compiles), without a planner.
    out = capsys.readouterr().out
    assert _status_steps(out, 400)[0] == 4  # the first iteration steps every env
    assert all("plans/s" not in line for line in out.splitlines() if line.startswith("["))
    last = _rows(log_dir)[-1]
    assert int(last["plans"]) == 0 and int(last["planner_transitions"]) == 0
    assert float(last["mp_fraction"]) == 0.0


@pytest.mark.parametrize("argv, message", [
    (["--env", "nope"], "unknown env 'nope'"),
    (["--algo", "ppo"], "unknown algo 'ppo'"),
    (["--total-steps", "-5"], "total_steps must be >= 0"),
    (["--omega", "1.5"], "omega must be in [0, 1)"),
    (["--dq-mp", "0.05"], "dq_mp must be > dq_step"),
    (["--num-envs", "0"], "num_envs must be >= 1"),
    (["--max-minutes", "-1"], "max_minutes must be >= 0"),
    (["--status-interval-s", "-1"], "status_interval_s must be >= 0"),
    (["--replay-capacity", "10", "--start-steps", "100"],
     "replay_capacity = 10 must be >= batch_size = 256 and >= start_steps = 100"),
    (["--replay-capacity", "5000"], "replay_capacity = 5000 must be >= batch_size = 256 and >= start_steps = 10000"),
    (["--replay-capacity", "100", "--start-steps", "0", "--batch-size", "128"],
     "replay_capacity = 100 must be >= batch_size = 128"),
])
def test_cli_rejects_bad_input(argv, message, tmp_path, capsys):
    rc = train.main(argv + ["--log-dir", str(tmp_path / "x")])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists(), "nothing may be written for a rejected config"


def test_cli_refuses_a_log_dir_holding_another_run(tmp_path, capsys):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.csv").write_text("env_steps\n1\n")
    assert train.main(["--log-dir", str(tmp_path / "run")]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert train.main(["--log-dir", str(tmp_path / "empty"), "--resume"]) == 2


def test_cli_names_a_log_dir_it_cannot_create_or_write(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    assert train.main(["--log-dir", str(afile / "run")]) == 2  # its parent is a file
    err = capsys.readouterr().err
    assert err.strip() == f"error: cannot create or write the log dir {afile / 'run'}: Not a directory"
    assert train.main(["--log-dir", str(afile)]) == 2
    assert capsys.readouterr().err.strip() == (f"error: log dir {afile} is a file, not a directory; "
                                               f"choose another --log-dir")
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        assert train.main(["--log-dir", str(locked / "run")]) == 2
        assert f"cannot create or write the log dir {locked / 'run'}: Permission denied" in capsys.readouterr().err


def _saved_run(tmp_path, *flags, steps=None) -> Path:
    """A log dir as a TINY MoPA-SAC run leaves it (config.json, and a checkpoint at env step `steps`), built
    without compiling anything: the checkpoint's arrays are a stand-in."""
    log_dir = tmp_path / "run"
    config = run_dir.prepare_log_dir(resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir), *flags]))
    if steps is not None:
        meta = {"counters": Counters(env_steps=steps).to_dict(), "config": json.loads(config.to_json())}
        ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    return log_dir


def test_resume_takes_the_saved_config_and_only_the_flags_given(tmp_path):
    log_dir = _saved_run(tmp_path)
    saved = resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir)])
    alone = resolve_config(["--log-dir", str(log_dir), "--resume"])
    assert alone == dataclasses.replace(saved, resume=True)
    more = resolve_config(["--log-dir", str(log_dir), "--resume", "--total-steps", "2000", "--critic-lr", "1e-3",
                           "--omega", "0.5", "--progress", "--num-envs", "4",  # --num-envs as saved: accepted
                           "--status-interval-s", "5"])
    assert more == dataclasses.replace(saved, resume=True, total_steps=2000, progress=True, status_interval_s=5.0,
                                       sac=dataclasses.replace(saved.sac, critic_lr=1e-3),
                                       preset=saved.preset.replace(omega=0.5))
    # The full first command plus --resume (the old way) gives the same config.
    assert resolve_config(TINY + ["--total-steps", "800", "--log-dir", str(log_dir), "--resume"]) == alone


@pytest.mark.parametrize("flags, named", [
    (["--num-envs", "8"], "--num-envs 8 (it has --num-envs 4)"),
    (["--replay-capacity", "50000"], "--replay-capacity 50000 (it has --replay-capacity 20000)"),
    (["--hidden", "32", "32"], "--hidden 32 32 (it has --hidden 256 256)"),
    (["--algo", "sac"], "--algo sac (it has --algo mopa_sac)"),
    (["--env", "sawyer_lift"], "--env sawyer_lift (it has --env reach2d)"),
    (["--batch-size", "128", "--reuse-m", "3"], "--reuse-m 3 (it has --reuse-m 15), --batch-size 128 (it has "
                                                "--batch-size 64)"),
])
def test_resume_refuses_a_flag_that_sets_a_shape(flags, named, tmp_path, capsys):
    log_dir = _saved_run(tmp_path, steps=400)
    assert train.main(["--log-dir", str(log_dir), "--resume", *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --resume cannot change {named} of the run in {log_dir}: ") and err.count("\n") == 1


def test_resume_mismatches_are_one_line_errors(tmp_path, capsys):
    def refused(argv=None) -> str:
        assert train.main(argv or ["--log-dir", str(log_dir), "--resume"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --resume") and err.count("\n") == 1, err
        return err

    log_dir = tmp_path / "nothing"
    assert "no run in" in refused()
    log_dir = _saved_run(tmp_path)
    assert f"the run in {log_dir} has no checkpoint yet" in refused()
    ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta={"counters": {}})
    assert "has no env step count" in refused()
    (log_dir / "checkpoint" / "meta.json").write_text("{not json")
    assert "cannot read" in refused()
    meta = {"counters": Counters(env_steps=800).to_dict(), "config": json.loads((log_dir / "config.json").read_text())}
    ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    assert f"the run in {log_dir} is done (800 of 800 env steps); pass a larger --total-steps" in refused()
    meta["config"]["num_envs"] = 8  # another run's checkpoint, or config.json edited by hand
    ckpt_lib.save(log_dir / "checkpoint", {"x": np.zeros(2)}, meta=meta)
    assert "has num_envs = 8, the run's config has 4" in refused(["--log-dir", str(log_dir), "--resume",
                                                                  "--total-steps", "2000"])
    (log_dir / "config.json").write_text("[1, 2]")
    assert "is not a training config" in refused()
    (log_dir / "config.json").write_text('{"preset": {}, "sac": {}, "unknown_field": 1}')
    assert "does not fit this version's TrainConfig" in refused()


def test_a_checkpoint_that_does_not_fit_names_the_array(tmp_path):
    tree = {"replay": {"obs": np.zeros((50, 3), np.float32)}, "key": np.zeros(2, np.uint32)}
    ckpt_lib.save(tmp_path / "ckpt", tree, meta={"counters": {}})
    assert ckpt_lib.load(tmp_path / "ckpt", tree)["tree"]["replay"]["obs"].shape == (50, 3)
    wider = {"replay": {"obs": np.zeros((80, 3), np.float32)}, "key": np.zeros(2, np.uint32)}
    with pytest.raises(ckpt_lib.CheckpointError, match=r"replay\.obs is float32\[50, 3\], the run expects "
                                                       r"float32\[80, 3\]"):
        ckpt_lib.load(tmp_path / "ckpt", wider)
    with pytest.raises(ckpt_lib.CheckpointError, match="has 2 arrays, the run expects 1"):
        ckpt_lib.load(tmp_path / "ckpt", {"key": np.zeros(2, np.uint32)})
    (tmp_path / "ckpt" / "arrays.npz").write_bytes(b"truncated")
    with pytest.raises(ckpt_lib.CheckpointError, match="cannot read .*arrays.npz"):
        ckpt_lib.load(tmp_path / "ckpt", tree)


INTRUDER = """
import sys
from mopa_jax.training import train
log_dir = sys.argv[1]
print("resume", train.main(["--log-dir", log_dir, "--resume"]), flush=True)
print("fresh", train.main(["--log-dir", log_dir, "--env", "reach2d"]), flush=True)
"""


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A 1200-step SAC run (TINY shapes) with checkpoints at env steps 400, 800 and 1200, of which it keeps the last
    two (`--keep-checkpoints` 2, the default). Right after its first save, with the run live, another process
    tries `--resume` and a fresh run in its log dir (the trainer waits for it). Returns the log dir, the run's
    exit code and output, and the intruder's."""
    log_dir = tmp_path_factory.mktemp("live") / "run"
    real_save, intruder = ckpt_lib.save, {}

    def save_then_intrude(directory, tree, meta=None, keep=2):
        result = real_save(directory, tree, meta, keep)
        if not intruder and Path(directory).name == "checkpoint":
            env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(Path(__file__).resolve().parent.parent))
            intruder["proc"] = subprocess.run([sys.executable, "-c", INTRUDER, str(log_dir)], env=env,
                                              capture_output=True, text=True, timeout=300)
        return result

    err, out = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        patch.setattr(ckpt_lib, "save", save_then_intrude)
        rc = train.main(TINY + ["--algo", "sac", "--total-steps", "1200", "--log-dir", str(log_dir)])
    return log_dir, rc, out.getvalue() + err.getvalue(), intruder["proc"]


def test_a_live_run_has_one_owner_and_finishes_unharmed(live_run):
    log_dir, rc, output, intruder = live_run
    owner = rf"the trainer of PID {os.getpid()} on host {re.escape(socket.gethostname())} \(since [^)]+\)"
    refused = rf"error: log dir {re.escape(str(log_dir))} is in use by {owner}, which holds " \
              rf"{re.escape(str(log_dir / run_dir.LOCK_FILE))}; wait for it to finish or stop it, or choose another " \
              rf"--log-dir"
    assert intruder.returncode == 0, intruder.stderr[-3000:]
    assert intruder.stdout.split() == ["resume", "2", "fresh", "2"]  # the exit code of the other refusals
    assert re.fullmatch(rf"{refused}\n{refused}\n", intruder.stderr), intruder.stderr
    # The live run went on: every row and checkpoint, the last two checkpoints kept, the lock released.
    assert rc == 0, output[-3000:]
    assert "Traceback" not in output and "done: 1200 env steps" in output
    assert [int(r["env_steps"]) for r in _rows(log_dir)] == [400, 800, 1200]
    assert [m["counters"]["env_steps"] for _, m in ckpt_lib.list_checkpoints(log_dir / "checkpoint")] == [1200, 800]
    assert not (log_dir / run_dir.LOCK_FILE).exists()


def _copy_run(live_run, tmp_path) -> tuple[Path, Path, Path]:
    """A copy of the live run's log dir: (log dir, newest checkpoint's arrays folder, the previous one's)."""
    log_dir = tmp_path / "run"
    shutil.copytree(live_run[0], log_dir, ignore=shutil.ignore_patterns("tb"))
    (newest, _), (previous, _) = ckpt_lib.list_checkpoints(log_dir / "checkpoint")
    return log_dir, newest, previous


@pytest.mark.parametrize("how, reason", [
    ("flipped", r"file (ocdbt\.process_0/)?d/\w+ fails its crc32c? checksum \(its bytes changed since the save\)"),
    ("no_metadata", "file _METADATA is missing")])
def test_resume_passes_over_a_damaged_newest_checkpoint_in_one_line(live_run, tmp_path, capfd, how, reason):
    """4,000 bytes flipped in each array data file of the newest checkpoint, or its `_METADATA` deleted: the resume
    goes on from the previous checkpoint (env step 800: its counters, so its first status line is at 804), with one
    line naming the damaged one, why, and the 400 env steps lost."""
    log_dir, newest, previous = _copy_run(live_run, tmp_path)
    damage(newest, how)
    rc = train.main(["--log-dir", str(log_dir), "--resume", "--total-steps", "1204"])
    out, err = capfd.readouterr()
    assert rc == 0, err[-3000:]
    assert "Traceback" not in out + err
    [warning] = [line for line in err.splitlines() if line.startswith("warning:")]
    assert re.fullmatch(rf"warning: --resume: skipped the checkpoint of env step 1200: cannot read "
                        rf"{re.escape(str(newest))}: {reason}; resuming from the previous checkpoint "
                        rf"{re.escape(str(previous))} \(env step 800\) \(400 env steps lost\)", warning), warning
    assert _status_steps(out, 1204)[0] == 804
    assert ckpt_lib.read_meta(log_dir / "checkpoint")["counters"]["env_steps"] == 1204


def test_resume_ignores_a_save_interrupted_before_meta_json_moved(live_run, tmp_path, capfd):
    """A later save cut off after its arrays were written (here: a copy of the newest, its data files then cut to
    half), before meta.json named it: the resume reads the checkpoint meta.json names (env step 1200), says
    nothing about the orphan, and its next save removes it."""
    log_dir, newest, _ = _copy_run(live_run, tmp_path)
    orphan = newest.with_name(f"arrays-{int(newest.name.split('-')[1]) + 1}")
    shutil.copytree(newest, orphan)
    damage(orphan, "truncated")
    rc = train.main(["--log-dir", str(log_dir), "--resume", "--total-steps", "1204"])
    out, err = capfd.readouterr()
    assert rc == 0, err[-3000:]
    assert "Traceback" not in out + err and "warning:" not in err
    assert _status_steps(out, 1204)[0] == 1204
    assert not orphan.exists()
    assert [m["counters"]["env_steps"] for _, m in ckpt_lib.list_checkpoints(log_dir / "checkpoint")] == [1204, 1200]


def test_evaluate_falls_back_too_and_no_readable_checkpoint_is_one_error_line(live_run, tmp_path, capfd):
    """`evaluate` on the newest damaged evaluates the previous one with one line; with every checkpoint damaged
    `--resume` fails with one error line (exit code 1) and `evaluate` with one (its exit code 2), no traceback."""
    log_dir, newest, previous = _copy_run(live_run, tmp_path)
    damage(newest, "flipped")
    assert evaluate.main(["--checkpoint", str(log_dir), "--episodes", "2"]) == 0
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and out.startswith("success_rate")
    [warning] = [line for line in err.splitlines() if line.startswith("warning:")]
    assert warning.startswith(f"warning: evaluate: skipped the checkpoint of env step 1200: cannot read {newest}: ")
    assert warning.endswith(f"; evaluating the previous checkpoint {previous} (env step 800) (400 env steps older)")
    damage(previous, "flipped")
    assert train.main(["--log-dir", str(log_dir), "--resume", "--total-steps", "1204"]) == 1
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    [error] = [line for line in err.splitlines() if line.startswith("error")]
    assert error.startswith(f"error: --resume: no readable checkpoint in {log_dir / 'checkpoint'}: cannot read "
                            f"{newest}: file ") and f"; cannot read {previous}: file " in error
    assert err.splitlines()[-1] == error and "checksum" in error
    assert evaluate.main(["--checkpoint", str(log_dir), "--episodes", "2"]) == 2
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and err.count("\n") == 1
    assert err.startswith(f"error: cannot load the checkpoint in {log_dir / 'checkpoint'}: CheckpointError: no "
                          f"readable checkpoint in ")


def test_a_stale_lock_of_a_gone_trainer_is_taken_over_with_one_line(tmp_path, capsys):
    """What a killed trainer leaves: its lock file naming it, unlocked (the kernel drops the lock of a dead
    process). The next run takes it over and says so; it then names this process, and `release` removes it."""
    log_dir = _saved_run(tmp_path, steps=400)
    run_dir.release(log_dir)
    gone = {"pid": 4194305, "host": "gpu-7", "since": "2026-12-24T01:02:03"}  # a PID above Linux's maximum
    (log_dir / run_dir.LOCK_FILE).write_text(json.dumps(gone))
    capsys.readouterr()
    run_dir.prepare_log_dir(resolve_config(["--log-dir", str(log_dir), "--resume"]))
    assert capsys.readouterr().err == (f"log dir {log_dir}: taking over the lock of the trainer of PID 4194305 on "
                                       f"host gpu-7 (since 2026-12-24T01:02:03): it is gone without releasing it "
                                       f"(killed?)\n")
    assert json.loads((log_dir / run_dir.LOCK_FILE).read_text())["pid"] == os.getpid()
    run_dir.release(log_dir)
    assert not (log_dir / run_dir.LOCK_FILE).exists()


def test_progress_bar_keeps_the_total_after_a_resume(capsys):
    bar = train._progress(1500, 1048, True)
    for _ in range(120):  # 4 envs per iteration: the last one passes the total
        bar.update(train._bar_steps(bar, 4, 1500))
    bar.close()
    err = capsys.readouterr().err
    assert "1048/1500" in err and "1500/1500" in err and "1528" not in err  # not "1528step", without a total


def test_ctrl_c_while_starting_up_is_one_line(tmp_path, monkeypatch, capsys):
    def interrupted_build(config):  # Ctrl-C while the Trainer builds (before the loop's handler is set)
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "Trainer", interrupted_build)
    assert train.main(TINY + ["--log-dir", str(tmp_path / "run")]) == 130
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("interrupted outside the training loop (starting up or saving)")


def test_config_resolves_presets_and_overrides():
    cfg = resolve_config(["--env", "sawyer_lift", "--omega", "0.3"])
    assert cfg.preset.omega == 0.3 and cfg.preset.dq_mp == 0.5 and cfg.preset.reuse_m == 15
    assert cfg.steps == 1_500_000 and cfg.sac.reward_scale == 0.5
    assert resolve_config(["--algo", "sac"]).sac.reward_scale == 10.0
    assert resolve_config(["--total-steps", "123"]).steps == 123


def test_nan_losses_stop_the_run_with_a_checkpoint(tmp_path, capsys):
    log_dir = tmp_path / "nan"
    # Learning rates of 1e30 blow the networks up within a few updates: a genuine non-finite loss.
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", "2000", "--log-dir", str(log_dir),
                            "--actor-lr", "1e30", "--critic-lr", "1e30"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "non-finite SAC loss at env step" in err
    assert (log_dir / "checkpoint" / "meta.json").exists()


def test_max_minutes_stops_with_a_final_row_and_checkpoint(tmp_path, capsys):
    import json

    log_dir = tmp_path / "budget"
    # 0.6 s of budget: the deadline passes during the first loop iteration (compiles take longer).
    rc = train.main(TINY + ["--algo", "sac", "--total-steps", "1000000", "--log-dir", str(log_dir),
                            "--max-minutes", "0.01"])
    assert rc == 0
    assert "--max-minutes 0.01 reached at env step" in capsys.readouterr().err
    rows = _rows(log_dir)
    steps = json.loads((log_dir / "checkpoint" / "meta.json").read_text())["counters"]["env_steps"]
    assert 0 < steps < 1_000_000 and int(rows[-1]["env_steps"]) == steps

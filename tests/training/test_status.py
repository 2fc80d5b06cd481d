"""The training status line (`mopa_jax.training.status`): formatting, windows and timing, with fixed numbers."""

import math

from mopa_jax.training.status import Snapshot, due, format_status, phase_shares, rate, status_line

SHARES = {"decide": 0.05, "planner_wait": 0.2, "env_step": 0.6, "update": 0.1}


def test_format_status_with_a_planner():
    line = format_status(elapsed_s=62.7, env_steps=40_960, total_steps=1_500_000, steps_per_s=650.4, success=0.125,
                         planner_fraction=0.3125, plans_per_s=45.2, updates=30_720, shares=SHARES)
    assert line == ("[  1:02] 40,960/1,500,000 env steps  650 steps/s  success 0.12  planner 0.31 (45 plans/s)  "
                    "updates 30,720  time: decide 5% planner_wait 20% env_step 60% update 10% eval 0% checkpoint 0% "
                    "other 5%")


def test_format_status_without_episodes_decisions_or_planner():
    # No episode finished in the window: said in words; no decision: "-"; slow rates keep one decimal; hours stay
    # minutes.
    line = format_status(elapsed_s=3725.0, env_steps=4, total_steps=800, steps_per_s=0.04, success=None,
                         planner_fraction=None, plans_per_s=2.25, updates=0, shares={})
    assert line == ("[ 62:05] 4/800 env steps  0.0 steps/s  success (no episode ended yet)  planner - (2.2 plans/s)  "
                    "updates 0  "
                    "time: decide 0% planner_wait 0% env_step 0% update 0% eval 0% checkpoint 0% other 100%")
    # An algo without a planner shows none; phases that overrun the window (clock skew) leave other at 0%.
    line = format_status(elapsed_s=5.0, env_steps=12_345, total_steps=1_000_000, steps_per_s=12_345.6, success=1.0,
                         planner_fraction=None, plans_per_s=None, updates=1_024,
                         shares={"decide": 0.5, "env_step": 0.6})
    assert line == ("[  0:05] 12,345/1,000,000 env steps  12,346 steps/s  success 1.00  updates 1,024  "
                    "time: decide 50% planner_wait 0% env_step 60% update 0% eval 0% checkpoint 0% other 0%")


def test_status_line_describes_the_window_between_two_snapshots():
    prev = Snapshot(clock=100.0, env_steps=1_000, updates=64, decisions=900, planner_decisions=100, plans=90,
                    episodes=10, successes=1, phase_s={"decide": 1.0, "planner_wait": 2.0, "env_step": 3.0},
                    planner_steps=400, planner_steps_max=9, episode_return_sum=-5.0)
    now = Snapshot(clock=110.0, env_steps=7_500, updates=6_464, decisions=1_900, planner_decisions=350, plans=540,
                   episodes=18, successes=3, phase_s={"decide": 1.5, "planner_wait": 4.0, "env_step": 9.0,
                                                      "update": 1.0},
                   planner_steps=1_400, planner_steps_max=17, episode_return_sum=7.0, q_mean=88.04)
    line = status_line(prev, now, elapsed_s=130.0, total_steps=10_000, planner=True, q_bound=40.0)
    # 6,500 steps / 10 s; 2 of 8 episodes succeeded, returning 12 / 8; 250 of 1,000 decisions planned, their H
    # 1,000 / 250, the longest 17; 450 plans / 10 s; phases 0.5 + 2 + 6 + 1 of 10 s, the other 0.5 s.
    assert line == ("[  2:10] 7,500/10,000 env steps  650 steps/s  success 0.25  planner 0.25 (45 plans/s)  "
                    "updates 6,464  return 1.50  H 4.0 (max 17)  Q 88.0 (bound 40.0)  "
                    "time: decide 5% planner_wait 20% env_step 60% update 10% eval 0% checkpoint 0% other 5%")
    assert "planner" not in status_line(prev, now, elapsed_s=130.0, total_steps=10_000, planner=False).split("time:")[0]
    # The first window of a run (nothing finished yet) does not divide by zero.
    start = Snapshot(clock=5.0)
    # No ended episode: no return; no planner option: "H -"; no update yet (Q nan): no Q.
    assert status_line(start, start, elapsed_s=0.0, total_steps=10, planner=True, q_bound=40.0) == (
        "[  0:00] 0/10 env steps  0.0 steps/s  success (no episode ended yet)  planner - (0.0 plans/s)  updates 0  "
        "H -  time: decide 0% planner_wait 0% env_step 0% update 0% eval 0% checkpoint 0% other 100%")


def test_a_status_line_is_due_first_at_once_then_every_interval_and_never_when_off():
    assert due(0.0, None, 60.0)  # none printed yet: right after the first loop iteration
    assert not due(159.9, 100.0, 60.0) and due(160.0, 100.0, 60.0) and due(500.0, 100.0, 60.0)
    assert not due(0.0, None, 0.0) and not due(1e9, 0.0, 0.0)  # 0 = off


def test_rates_and_shares():
    assert rate(650, 1.0) == 650.0 and math.isclose(rate(1, 0.0), 1e9)
    assert phase_shares({"decide": 1.0, "update": 3.0, "unknown": 9.0, "eval": 2.0}, 8.0) == {
        "decide": 0.125, "planner_wait": 0.0, "env_step": 0.0, "update": 0.375, "eval": 0.25, "checkpoint": 0.0}
    assert phase_shares({}, 0.0) == dict.fromkeys(("decide", "planner_wait", "env_step", "update", "eval",
                                                   "checkpoint"), 0.0)

"""The metrics rows (`training.metrics.eval_row`) and the evaluation's episode bookkeeping, with fixed numbers."""

from __future__ import annotations

import math
from collections import Counter
from types import SimpleNamespace

import numpy as np

from mopa_jax.training.evaluator import record_first, summarize
from mopa_jax.training.metrics import METRIC_FIELDS, Counters, Window, append_csv, diagnostic_columns, eval_row

EVAL = {"success_rate": 0.5, "return": 1.5, "contact_force": 0.25, "episode_length": 40.0, "mp_fraction": 0.1,
        "eval_contact_overflow_steps": 2, "eval_env_steps": 160}


def test_eval_row_from_counters_window_and_timing(tmp_path):
    counters = Counters(env_steps=1000, transitions=300, planner_transitions=40, reused_transitions=100,
                        updates=64, plan_status=Counter(planned=30, failed=10, direct=2), plans_too_long=3,
                        contact_overflow_steps=5, path_len_sum=420, episodes=14, successes=9)
    assert counters.decisions == 200 and counters.plans == 42
    window = Window(clock=100.0, env_steps=600, decisions=120, episodes=10, successes=7)  # 2 of 4 since
    losses = SimpleNamespace(critic_loss=np.float32(2.0), actor_loss=-1.0, alpha=0.5, entropy=-3.0)
    row = eval_row(counters, EVAL, now=110.0, start_wall=50.0, window=window,
                   timing={"decide": 1.0, "env_step": 3.0}, last_metrics=losses)
    assert set(row) == set(METRIC_FIELDS)
    assert row["wall_s"] == 60.0 and row["steps_per_s"] == 40.0 and row["decisions_per_s"] == 8.0
    assert row["plans"] == 42 and row["mean_path_len"] == 10.0
    assert (row["plan_planned"], row["plan_failed"], row["plan_interpolated"],
            row["plan_goal_adjusted"]) == (30, 10, 0, 0)
    assert row["plan_too_long"] == 3 and row["contact_overflow_steps"] == 5 and row["eval_contact_overflow_steps"] == 2
    # Shares of the window's 10 s of wall clock; the rest is other.
    assert row["time_decide"] == 0.1 and row["time_env_step"] == 0.3 and row["time_update"] == 0.0
    assert row["time_eval"] == 0.0 and row["time_other"] == 0.6
    assert row["train_success_rate"] == 0.5 and row["critic_loss"] == 2.0 and row["entropy"] == -3.0
    assert {k: row[k] for k in EVAL} == EVAL
    # Before any update and without finished training episodes: nan; no plans: a mean length of 0.
    empty = eval_row(Counters(), EVAL, now=1.0, start_wall=0.0, window=Window(0.0, 0, 0), timing={},
                     last_metrics=SimpleNamespace(critic_loss=1.0, actor_loss=1.0))
    assert math.isnan(empty["train_success_rate"]) and math.isnan(empty["alpha"])  # TD3: no alpha
    assert empty["mean_path_len"] == 0.0 and empty["time_decide"] == 0.0
    append_csv(tmp_path / "m.csv", row)
    append_csv(tmp_path / "m.csv", empty)
    lines = (tmp_path / "m.csv").read_text().splitlines()
    assert lines[0] == ",".join(METRIC_FIELDS) and len(lines) == 3


def test_evaluation_keeps_each_envs_first_episode():
    first = {k: np.zeros(3) for k in ("success", "ret", "length", "contact_force", "planner_fraction")}
    done = np.zeros(3, bool)

    def ended(mask, ret):
        n = len(mask)
        return SimpleNamespace(mask=np.array(mask), success=np.array(mask), ret=np.array(ret, float),
                               length=np.full(n, 5.0), contact_force=np.zeros(n), planner_fraction=np.full(n, 0.5))

    done = record_first(first, done, ended([False, True, False], [0.0, 2.0, 0.0]))
    done = record_first(first, done, ended([True, True, False], [1.0, 9.0, 0.0]))  # env 1's second: ignored
    assert done.tolist() == [True, True, False] and first["ret"].tolist() == [1.0, 2.0, 0.0]
    stats = {k: v.tolist() + [0.0] for k, v in first.items()}
    metrics = summarize(stats, take=2)
    assert metrics == {"success_rate": 1.0, "return": 1.5, "contact_force": 0.0, "episode_length": 5.0,
                       "mp_fraction": 0.5}


def test_diagnostic_columns_of_the_window():
    # Since the window began: 80 decisions (200 - 120) of which 30 planned (40 - 10) with H summing to 150 - 30;
    # 4 episodes ended (14 - 10) returning 26.0 - 10.0 in all.
    counters = Counters(transitions=300, planner_transitions=40, reused_transitions=100, episodes=14,
                        planner_steps=150, planner_steps_max=23, episode_return_sum=26.0)
    window = Window(clock=0.0, env_steps=0, decisions=120, episodes=10, planner_transitions=10, planner_steps=30,
                    episode_return_sum=10.0)
    cols = diagnostic_columns(counters, window)
    assert cols == {"direct_transitions": 160, "direct_fraction": 50 / 80, "planner_h_mean": 4.0,
                    "planner_h_max": 23, "train_return": 4.0}
    assert set(cols) <= set(METRIC_FIELDS) and METRIC_FIELDS[-len(cols):] == tuple(cols)
    # Nothing in the window (no decision, no planner option, no ended episode; no planner option ever): nan.
    idle = Counters(transitions=5, reused_transitions=0, planner_transitions=0)
    cols = diagnostic_columns(idle, Window.now(idle))
    assert cols["direct_transitions"] == 5
    assert all(math.isnan(cols[k]) for k in ("direct_fraction", "planner_h_mean", "planner_h_max", "train_return"))
    # The critics' means come from the last update chunk's metrics, nan before the first update.
    losses = SimpleNamespace(critic_loss=1.0, actor_loss=-2.0, alpha=0.1, entropy=1.0, q_mean=np.float32(12.5),
                             target_q_mean=12.0)
    row = eval_row(counters, EVAL, now=1.0, start_wall=0.0, window=window, timing={}, last_metrics=losses)
    assert row["q_mean"] == 12.5 and row["target_q_mean"] == 12.0 and row["planner_h_mean"] == 4.0
    assert math.isnan(eval_row(counters, EVAL, now=1.0, start_wall=0.0, window=window, timing={},
                               last_metrics=None)["q_mean"])


def test_counters_of_an_older_checkpoint_start_the_new_counts_at_zero():
    new = Counters(env_steps=7, planner_steps=9, planner_steps_max=4, episode_return_sum=-2.5,
                   plan_status=Counter(planned=2))
    assert Counters.from_dict(new.to_dict()) == new
    old = {k: v for k, v in new.to_dict().items()
           if k not in ("planner_steps", "planner_steps_max", "episode_return_sum")}
    restored = Counters.from_dict(old)
    assert restored.env_steps == 7 and restored.plan_status == Counter(planned=2)
    assert (restored.planner_steps, restored.planner_steps_max, restored.episode_return_sum) == (0, 0, 0.0)

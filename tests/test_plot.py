"""Success curves (mopa_jax/plot.py): grouping runs by method, mean and spread over seeds, the CSV."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from mopa_jax import plot


def _run(tmp_path, name, algo, seed, steps, success):
    d = tmp_path / name
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"algo": algo, "env": "reach2d", "seed": seed}))
    with (d / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "wall_s", "success_rate"])
        for s, v in zip(steps, success):
            w.writerow([s, 1.0, "" if v is None else v])
    return d


def test_mean_over_seeds_and_csv(tmp_path):
    runs = [_run(tmp_path, "m0", "mopa_sac", 0, [100, 200, 300], [0.0, 0.5, 1.0]),
            _run(tmp_path, "m1", "mopa_sac", 1, [104, 204, 304], [0.0, 0.25, 0.5]),
            _run(tmp_path, "s0", "sac", 0, [100, 200, 300], [0.0, 0.0, 0.125]),
            _run(tmp_path, "s1", "sac", 1, [100, 200], [0.0, 0.25])]
    groups = plot.group_runs(runs)
    assert list(groups) == ["mopa_sac (reach2d)", "sac (reach2d)"] and groups["sac (reach2d)"] == runs[2:]
    steps, values = plot.seed_curves(groups["mopa_sac (reach2d)"])
    np.testing.assert_array_equal(steps, [100, 200, 300])
    # Seed 1 on seed 0's grid: 200 lies between its 104 (0.0) and 204 (0.25) rows, 300 between 204 and 304
    # (0.5); 100 is 4 steps before its first row (held).
    np.testing.assert_allclose(values, [[0.0, 0.5, 1.0], [0.0, 0.24, 0.49]])
    steps, values = plot.seed_curves(groups["sac (reach2d)"])
    assert np.isnan(values[1, 2])  # the shorter run has no value past its last evaluation

    out = plot.plot_runs(runs, tmp_path / "curve.png", mean=True, csv_out=tmp_path / "curve.csv")
    assert out.stat().st_size > 1000
    rows = list(csv.DictReader((tmp_path / "curve.csv").open()))
    assert [r["method"] for r in rows] == ["mopa_sac (reach2d)"] * 3 + ["sac (reach2d)"] * 3
    last_mopa, last_sac = rows[2], rows[5]
    assert float(last_mopa["success_rate_mean"]) == 0.745 and float(last_mopa["success_rate_min"]) == 0.49
    assert float(last_sac["success_rate_mean"]) == 0.125 and last_sac["seed_1"] == "nan"


def test_cli_per_run_curves(tmp_path):
    runs = [_run(tmp_path, "a", "mopa_sac", 0, [10, 20], [0.0, 1.0]),
            _run(tmp_path, "b", "sac", 0, [10, 20], [0.0, None])]
    assert plot.main([str(r) for r in runs] + ["--out", str(tmp_path / "c.png"), "--labels", "A", "B"]) == 0
    assert (tmp_path / "c.png").exists()
    assert plot.main([str(tmp_path / "missing"), "--out", str(tmp_path / "d.png")]) == 2


DIAG_COLUMNS = ["env_steps", "success_rate", "train_success_rate", "mp_fraction", "actor_loss", "alpha", "entropy",
                "q_mean", "target_q_mean", "direct_fraction", "planner_h_mean", "planner_h_max", "mean_path_len"]


def test_diagnostics_figure_of_one_run(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"algo": "mopa_sac", "env": "sawyer_assembly", "seed": 0,
                                               "sac": {"gamma": 0.99}, "derived": {"q_bound": 40.0}}))
    with (d / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(DIAG_COLUMNS)
        w.writerow([20000, 0.0, "nan", 0.9, -23.1, 0.66, 4.8, 19.0, 19.5, 0.1, 7.5, 30, 7.6])
        w.writerow([40000, 0.0, "nan", 1.0, -29.6, 0.014, -6.2, 29.0, 29.4, 0.02, 4.2, 41, 4.2])
        w.writerow([60000, 0.25, 0.5, 1.0, -87.1, 0.1, -7.0, 88.0, 87.0, 0.0, 4.3, 41, 4.3])
    out = tmp_path / "diag.png"
    assert plot.main([str(d), "--diagnostics", "--out", str(out)]) == 0
    assert out.stat().st_size > 20_000
    # An older run's CSV without the diagnostic columns and a run dir without config.json still draw.
    old = _run(tmp_path, "old", "sac", 0, [10, 20], [0.0, 0.5])
    (old / "config.json").unlink()
    assert plot.plot_diagnostics(old, tmp_path / "old.png").stat().st_size > 10_000
    with pytest.raises(SystemExit):  # one run only
        plot.main([str(d), str(old), "--diagnostics"])


def test_the_soft_bound_adds_the_entropy_bonus_of_later_decisions():
    # 90% planned decisions of mean H 7.5 and 10% direct ones (H = 1): a decision takes 6.85 env steps.
    h = plot.mean_decision_h(np.array([0.1, 1.0]), np.array([7.5, np.nan]))
    np.testing.assert_allclose(h, [6.85, 1.0])
    # alpha 0.66 x entropy 4.8 = 3.168 per later decision, discounted gamma^H per decision:
    # 40 + 3.168 x 0.99^H / (1 - 0.99^H); a negative bonus (entropy < 0) leaves the reward bound.
    bound = plot.soft_q_bound(40.0, 0.99, np.array([0.66, 0.66, 0.1]), np.array([4.8, 4.8, -7.0]),
                              np.array([7.5, 1.0, 4.2]))
    g = 0.99 ** 7.5
    np.testing.assert_allclose(bound, [40.0 + 3.168 * g / (1 - g), 40.0 + 3.168 * 99.0, 40.0], rtol=1e-9)

"""Success curves (mopa_jax/plot.py): grouping runs by method, mean and spread over seeds, the CSV."""

from __future__ import annotations

import csv
import json

import numpy as np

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

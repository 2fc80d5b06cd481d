"""Every benchmark runs in `--quick` form and writes a valid JSON record, so none can rot unnoticed."""

import json

from benchmarks import run as bench_run


def test_quick_run_of_every_benchmark_writes_json(tmp_path):
    path = bench_run.main(["--quick", "--out-dir", str(tmp_path)])
    record = json.loads(path.read_text())
    assert set(record["results"]) >= set(bench_run.BENCHMARKS)
    for key in ("device", "jax", "mujoco", "ompl", "commit", "date"):
        assert record[key], key
    assert record["results"]["sac_update"]["scan"]["updates_per_s"] > 0
    assert record["results"]["reference"]["push2d"]["env_steps_per_s"] > 0
    train = record["results"]["train"]
    assert train["push2d/mopa_sac"]["plans"] > 0 and train["push2d/sac"]["plans"] == 0


def test_cpu_peer_processes_keep_jax_on_the_cpu(monkeypatch):
    """The CPU peer's processes import JAX (`make`): with JAX_PLATFORMS unset in the parent, as on a GPU machine,
    they are still restricted to the CPU (issue 36: 16 of them took the GPU's memory)."""
    from benchmarks import cpu_peer

    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    out = cpu_peer.measure("reach2d", procs=1, seconds=0.2)
    assert out["jax_platforms"] == ["cpu"] and out["steps"] > 0

"""Data-parallel training (`mopa_jax.parallel`) on 4 fake CPU devices.

XLA's device count is fixed when JAX initialises, and this pytest process already runs JAX on one CPU
device, so each check runs in a subprocess with `--xla_force_host_platform_device_count=4`.
"""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mopa_jax.training.train_config import resolve_config
from tests.training.tiny import TINY

ROOT = Path(__file__).resolve().parent.parent

# Sets up the subprocess like conftest.py (CPU, persistent compilation cache) before the test's own code.
PRELUDE = f"""
import mopa_jax
import jax
jax.config.update("jax_compilation_cache_dir", {str(ROOT / ".jax_cache")!r})
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
assert jax.device_count() == 4, jax.devices()
"""


def _run_on_4_devices(code: str, timeout: float) -> str:
    """Run `code` in a fresh Python on 4 fake CPU devices; returns its stdout (fails the test on rc != 0)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=4",  # mopa_jax adds its own CPU flags
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", PRELUDE + textwrap.dedent(code)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-6000:]}"
    return proc.stdout


UPDATE_CHECK = """
import functools
import jax.numpy as jnp
import numpy as np
from mopa_jax import parallel, replay as replay_lib
from mopa_jax.agents import sac as sac_lib, td3 as td3_lib

obs_size, action_size, capacity = 6, 3, 400
buffer = replay_lib.ReplayBuffer(capacity=capacity, obs_size=obs_size, action_size=action_size)
k = jax.random.split(jax.random.PRNGKey(0), 6)
rows = 300
batch = replay_lib.Transition(
    obs=jax.random.normal(k[0], (rows, obs_size)),
    action=jax.random.uniform(k[1], (rows, action_size), minval=-1, maxval=1),
    reward=jax.random.normal(k[2], (rows,)), next_obs=jax.random.normal(k[3], (rows, obs_size)),
    done=(jax.random.uniform(k[4], (rows,)) < 0.1).astype(jnp.float32),
    steps=jax.random.randint(k[5], (rows,), 1, 10).astype(jnp.float32))
replay = replay_lib.insert(replay_lib.init(buffer), batch)

mesh = parallel.make_mesh(4)
rep, split = parallel.replicated(mesh), parallel.split_leading(mesh)
sharded_replay = jax.device_put(replay, parallel.replay_shardings(mesh, replay))
assert len(sharded_replay.data.obs.sharding.device_set) == 4

sac_config = sac_lib.SACConfig(batch_size=64, hidden=(32, 32))
td3_config = td3_lib.TD3Config.from_sac(sac_config)
for name, init, update_many, config in (
        ("sac", sac_lib.init_sac_state, sac_lib.sac_update_many, sac_config),
        ("td3", td3_lib.init_td3_state, td3_lib.td3_update_many, td3_config)):
    state = init(jax.random.PRNGKey(1), config, obs_size, action_size)
    key = jax.random.PRNGKey(2)
    single = jax.jit(functools.partial(update_many, config=config, num_updates=8))
    sharded = jax.jit(functools.partial(update_many, config=config, num_updates=8, batch_sharding=split),
                      out_shardings=(rep, None))
    compiled = sharded.lower(jax.device_put(state, rep), sharded_replay, key).compile().as_text()
    assert "all-reduce" in compiled, "no cross-device reduction: the update did not run data-parallel"
    s1, m1 = single(state, replay, key)
    s4, m4 = sharded(jax.device_put(state, rep), sharded_replay, key)
    leaves = jax.tree.leaves(s4)
    assert all(x.sharding.is_fully_replicated and len(x.sharding.device_set) == 4 for x in leaves), name
    for a, b in zip(jax.tree.leaves(s1), leaves):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5, err_msg=name)
    for a, b in zip(jax.tree.leaves(m1), jax.tree.leaves(m4)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-5, err_msg=name)
    moved = max(float(jnp.max(jnp.abs(a - b)))
                for a, b in zip(jax.tree.leaves(s1.q_params), jax.tree.leaves(state.q_params)))
    assert moved > 1e-4, f"{name}: the update did not change the critics"
    print(name, "ok")
"""


def test_sharded_update_equals_the_single_device_update_of_the_whole_batch():
    """SAC and TD3: 8 updates on a replay split over 4 devices = the same 8 updates on one device."""
    out = _run_on_4_devices(UPDATE_CHECK, timeout=600)
    assert "sac ok" in out and "td3 ok" in out


def test_tiny_mopa_sac_run_on_4_devices(tmp_path):
    """The whole trainer (planner pool included) on 4 fake devices, one env per device."""
    log_dir = tmp_path / "run"
    argv = TINY + ["--num-envs", "4", "--devices", "4", "--algo", "mopa_sac", "--total-steps", "300",
                   "--start-steps", "100", "--log-dir", str(log_dir)]
    out = _run_on_4_devices(f"""
        import csv
        from mopa_jax.training import run_dir, train
        from mopa_jax.training.train_config import resolve_config

        config = run_dir.prepare_log_dir(resolve_config({argv!r}))
        trainer = train.Trainer(config)
        try:
            trainer.run()
            rs = trainer.device_steps.init_rollout(jax.random.PRNGKey(0))
        finally:
            trainer.close()
        assert trainer.device_steps.shardings.mesh.size == 4
        assert len(rs.env.obs.sharding.device_set) == 4 and not rs.env.obs.sharding.is_fully_replicated
        rows = list(csv.DictReader(open({str(log_dir / "metrics.csv")!r})))
        last = rows[-1]
        assert int(last["env_steps"]) >= 300 and int(last["updates"]) > 0 and int(last["plans"]) > 0, last
        assert last["critic_loss"] not in ("", "nan"), last
        print("run ok", last["env_steps"], last["updates"])
    """, timeout=1500)
    assert "run ok" in out
    assert (log_dir / "checkpoint" / "meta.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--num-envs", "6", "--devices", "4"], "devices = 4 must divide num_envs = 6"),
    (["--num-envs", "4", "--devices", "4", "--batch-size", "66"], "devices = 4 must divide batch_size = 66"),
    (["--devices", "-1"], "devices must be >= 0"),
])
def test_devices_must_divide_the_batch(argv, message):
    with pytest.raises(ValueError, match=message):
        resolve_config(argv)


def test_more_devices_than_visible_is_refused(tmp_path, capsys):
    from mopa_jax.training import train

    assert train.main(["--num-envs", "8", "--devices", "8", "--log-dir", str(tmp_path / "x")]) == 2
    assert "only 1 device(s) are visible" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_all_visible_devices_must_divide_the_batch(monkeypatch):
    """`--devices 0` takes every visible device; that count, known only on the machine, must divide the batch. An
    explicit count is the config's to check (above)."""
    import jax

    from mopa_jax import parallel

    monkeypatch.setattr(jax, "local_device_count", lambda: 4)  # the machine's count, as 4 GPUs would report it
    assert parallel.resolve_devices(0, 8, 64, 100) == 4
    with pytest.raises(ValueError, match=r"the 4 visible devices \(devices = 0\) must divide num_envs = 6"):
        parallel.resolve_devices(0, 6, 64, 100)
    with pytest.raises(ValueError, match="batch_size = 66"):
        parallel.resolve_devices(0, 8, 66, 100)
    assert parallel.resolve_devices(2, 6, 64, 100) == 2
    with pytest.raises(ValueError, match="only 4 device"):
        parallel.resolve_devices(8, 8, 64, 100)

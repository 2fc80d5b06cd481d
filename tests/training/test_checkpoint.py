"""`mopa_jax.training.checkpoint` on orbax-checkpoint: round trips, refusals, interrupted saves, other shardings."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mopa_jax.training import checkpoint as ckpt_lib

ROOT = Path(__file__).resolve().parents[2]


class State(NamedTuple):
    params: dict
    step: jax.Array


def _tree(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"sac": State({"kernel": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
                          "bias": jnp.asarray(rng.normal(size=3), jnp.bfloat16)}, jnp.int32(seed + 5)),
            "replay": {"obs": rng.normal(size=(6, 2)),  # NumPy float64: kept as it is
                       "done": jnp.asarray(rng.random(6) > 0.5), "size": np.int64(6)},
            "key": jax.random.PRNGKey(seed), "hidden": [jnp.arange(3, dtype=jnp.int8)]}


def _assert_same(a, b) -> None:
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert np.asarray(x).dtype == np.asarray(y).dtype and np.shape(x) == np.shape(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_keeps_values_dtypes_structure_key_and_meta(tmp_path):
    tree = _tree(1)
    meta = {"counters": {"env_steps": 1234, "wall_s": 5.5}, "config": {"algo": "mopa_sac", "hidden": [256, 256]}}
    ckpt_lib.save(tmp_path / "ckpt", tree, meta)
    assert ckpt_lib.exists(tmp_path / "ckpt") and not ckpt_lib.exists(tmp_path / "nothing")
    restored = ckpt_lib.load(tmp_path / "ckpt", _tree(2))  # the template's values do not matter
    _assert_same(restored["tree"], tree)
    assert isinstance(restored["tree"]["sac"], State)
    assert isinstance(restored["tree"]["sac"].step, jax.Array)
    assert isinstance(restored["tree"]["replay"]["obs"], np.ndarray)
    np.testing.assert_array_equal(jax.random.uniform(restored["tree"]["key"]), jax.random.uniform(tree["key"]))
    for got in (restored["meta"], ckpt_lib.read_meta(tmp_path / "ckpt")):
        assert {k: v for k, v in got.items() if k != "checkpoint"} == meta
    # An abstract template (what evaluate.load_agent passes) restores the same values as jax arrays.
    abstract = jax.tree.map(lambda x: x if isinstance(x, (np.ndarray, np.generic)) else
                            jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    _assert_same(ckpt_lib.load(tmp_path / "ckpt", abstract)["tree"], tree)


def test_a_relative_directory_is_taken_against_the_working_directory(tmp_path, monkeypatch):
    """orbax refuses relative paths; save / load / read_meta / exists take one as the user typed it."""
    (tmp_path / "a").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    ckpt_lib.save("runs/x/checkpoint", _tree(1), {"n": 1})
    assert (tmp_path / "a" / "runs" / "x" / "checkpoint" / "meta.json").is_file()
    monkeypatch.chdir(tmp_path)  # the same checkpoint from another working directory
    assert ckpt_lib.exists("a/runs/x/checkpoint") and ckpt_lib.read_meta("a/runs/x/checkpoint")["n"] == 1
    _assert_same(ckpt_lib.load("a/runs/x/checkpoint", _tree(0))["tree"], _tree(1))


def _kept(directory: Path) -> dict[str, int]:
    """{arrays folder: meta "n"} of the checkpoints kept in `directory` (each a folder beside its meta file)."""
    names = {p.name for p in directory.iterdir()}
    folders = sorted(n for n in names if n.startswith("arrays-") and not n.endswith(".json"))
    assert names == {"meta.json", *folders, *(f + ".json" for f in folders)}, names  # nothing else is left
    return {f: json.loads((directory / f"{f}.json").read_text())["n"] for f in folders}


def test_a_save_keeps_the_newest_checkpoints_and_removes_older_ones(tmp_path):
    """The default keeps 2 (each an arrays folder with its own meta file), `keep=1` one; the newest is read."""
    for n in (1, 2, 3):
        ckpt_lib.save(tmp_path / "ckpt", _tree(n), {"n": n})
    restored = ckpt_lib.load(tmp_path / "ckpt", _tree(0))
    _assert_same(restored["tree"], _tree(3))
    assert restored["meta"]["n"] == 3 and not restored.skipped
    assert restored.path.name == restored["meta"]["checkpoint"]["arrays"]
    assert sorted(_kept(tmp_path / "ckpt").values()) == [2, 3]
    assert [meta["n"] for _, meta in ckpt_lib.list_checkpoints(tmp_path / "ckpt")] == [3, 2]
    ckpt_lib.save(tmp_path / "ckpt", _tree(4), {"n": 4}, keep=1)
    assert list(_kept(tmp_path / "ckpt").values()) == [4]
    with pytest.raises(ValueError, match="keep must be >= 1"):
        ckpt_lib.save(tmp_path / "ckpt", _tree(5), {"n": 5}, keep=0)


def test_a_template_of_another_structure_shape_or_dtype_is_a_one_line_error(tmp_path):
    ckpt_lib.save(tmp_path / "ckpt", _tree(), {})
    cases = [({"key": jax.random.PRNGKey(0)}, "has 8 arrays, the run expects 1"),
             ({**_tree(), "key": jnp.zeros(3, jnp.uint32)}, r"key is uint32\[2\], the run expects uint32\[3\]"),
             ({**_tree(), "hidden": [jnp.arange(3, dtype=jnp.int32)]},
              r"hidden.0 is int8\[3\], the run expects int32\[3\]"),
             ({**_tree(), "renamed": _tree()["key"], "key": None}, "has no array renamed")]
    for template, message in cases:
        with pytest.raises(ckpt_lib.CheckpointError, match=message) as err:
            ckpt_lib.load(tmp_path / "ckpt", template)
        assert str(tmp_path / "ckpt") in str(err.value) and "\n" not in str(err.value)


# After the failed read, orbax's asyncio loop reports a callback on a closed loop: not this test's concern.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_missing_and_unreadable_checkpoints_are_errors_naming_the_file(tmp_path):
    for call in (lambda d: ckpt_lib.load(d, _tree()), ckpt_lib.read_meta):
        with pytest.raises(ckpt_lib.CheckpointError, match=f"no checkpoint in {tmp_path / 'missing'}"):
            call(tmp_path / "missing")
    ckpt_lib.save(tmp_path / "ckpt", _tree(), {})
    arrays = tmp_path / "ckpt" / ckpt_lib.read_meta(tmp_path / "ckpt")["checkpoint"]["arrays"]
    for data in (arrays / "d").iterdir():  # the OCDBT data files, truncated
        data.write_bytes(b"xx")
    with pytest.raises(ckpt_lib.CheckpointError, match=f"cannot read {arrays}") as err:
        ckpt_lib.load(tmp_path / "ckpt", _tree())
    assert "\n" not in str(err.value)
    shutil.rmtree(arrays)
    with pytest.raises(ckpt_lib.CheckpointError, match=f"cannot read {arrays}: the arrays folder .* is missing"):
        ckpt_lib.load(tmp_path / "ckpt", _tree())
    (tmp_path / "ckpt" / "meta.json").write_text(json.dumps({"counters": {}}))
    with pytest.raises(ckpt_lib.CheckpointError, match="is not a checkpoint's meta file"):
        ckpt_lib.read_meta(tmp_path / "ckpt")


def flip_bytes(path: Path, count: int = 4000) -> None:
    """XOR `count` bytes in the middle of the file at `path` with 0xFF (all of them in a shorter file)."""
    data = bytearray(path.read_bytes())
    start = max(0, len(data) // 2 - count // 2)
    for i in range(start, min(len(data), start + count)):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def damage(arrays: Path, how: str) -> None:
    """Damage the checkpoint whose arrays folder is `arrays` as a disk or a user may: "flipped" (4,000 bytes of
    each file of its array data and b-tree), "no_metadata" (orbax's `_METADATA` deleted), "truncated" (each data
    file cut to half), "no_folder" (the folder gone)."""
    data = sorted(p for p in arrays.rglob("*") if p.is_file() and p.parent.name == "d")
    if how == "flipped":
        for path in data:
            flip_bytes(path)
    elif how == "no_metadata":
        (arrays / "_METADATA").unlink()
    elif how == "truncated":
        for path in data:
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif how == "no_folder":
        shutil.rmtree(arrays)
    else:
        raise ValueError(how)


@pytest.mark.parametrize("how, reason", [
    ("flipped", r"file (ocdbt\.process_0/)?d/\w+ fails its crc32c? checksum \(its bytes changed since the save\)"),
    ("no_metadata", "file _METADATA is missing"),
    ("truncated", r"file (ocdbt\.process_0/)?d/\w+ is \d+ bytes, \d+ when saved \(truncated or overwritten\)"),
    ("no_folder", "the arrays folder that its meta file names is missing")])
def test_a_damaged_newest_checkpoint_is_passed_over_for_the_previous_one(tmp_path, how, reason):
    directory = tmp_path / "ckpt"
    for n in (1, 2):
        ckpt_lib.save(directory, _tree(n), {"n": n})
    (newest, _), (previous, _) = ckpt_lib.list_checkpoints(directory)
    damage(newest, how)
    restored = ckpt_lib.load(directory, _tree(0))
    assert restored.meta["n"] == 1 and restored.path == previous
    _assert_same(restored.tree, _tree(1))
    [skipped] = restored.skipped
    assert skipped.path == newest and skipped.meta["n"] == 2
    assert re.fullmatch(f"cannot read {newest}: {reason}", skipped.reason), skipped.reason
    ckpt_lib.save(directory, _tree(3), {"n": 3})  # the next save keeps the newest two: the damaged one goes later
    assert [meta["n"] for _, meta in ckpt_lib.list_checkpoints(directory)] == [3, 2]


NONE_READABLE = """
import json, sys
from pathlib import Path
import jax.numpy as jnp, numpy as np
from mopa_jax.training import checkpoint as ckpt_lib
sys.path.insert(0, sys.argv[3])
from test_checkpoint import damage

directory = Path(sys.argv[1])
tree = {f"leaf{i}": jnp.arange(1000.0 * (i + 1)) for i in range(60)}  # many arrays: many reads in flight
tree["big"] = np.random.default_rng(0).normal(size=(100_000, 10)).astype(np.float32)
for n in (1, 2):
    ckpt_lib.save(directory, tree, {"n": n})
for arrays, meta in ckpt_lib.list_checkpoints(directory):
    damage(arrays, sys.argv[2])
    if "unchecked" in sys.argv:  # a checkpoint without the file list (before it had one): orbax finds the damage
        for path in (directory / "meta.json", arrays.with_name(arrays.name + ".json")):
            data = json.loads(path.read_text()) if path.exists() else None
            if data and data["checkpoint"]["arrays"] == arrays.name:
                del data["checkpoint"]["files"]
                path.write_text(json.dumps(data))
try:
    ckpt_lib.load(directory, tree)
except ckpt_lib.CheckpointError as err:
    print(f"error: {err}")
"""


@pytest.mark.parametrize("how, checked", [("flipped", True), ("truncated", False), ("flipped", False)])
def test_when_no_checkpoint_can_be_read_the_error_is_one_line_and_nothing_else(tmp_path, how, checked):
    """Every checkpoint damaged: one line naming each and why; nothing on stderr. Without the file list (older
    checkpoints) orbax meets the damage itself, with dozens of reads in flight: TensorStore used to complete them
    into orbax's closed event loop, a `RuntimeError: Event loop is closed` traceback each (`_DrainingLoop`)."""
    proc = subprocess.run([sys.executable, "-c", NONE_READABLE, str(tmp_path / "ckpt"), how,
                           str(ROOT / "tests" / "training"), *([] if checked else ["unchecked"])],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith(f"error: no readable checkpoint in {tmp_path / 'ckpt'}: cannot read ")
    assert proc.stdout.count("\n") == 1 and proc.stdout.count("; cannot read ") == 1, proc.stdout
    assert "Traceback" not in proc.stderr and "Event loop is closed" not in proc.stderr, proc.stderr[-3000:]
    assert "NoneType" not in proc.stdout
    if checked:
        assert "checksum" in proc.stdout
    else:  # TensorStore's own reason, without its spec
        assert re.search(r"(DATA_LOSS|OUT_OF_RANGE|FAILED_PRECONDITION): ", proc.stdout) and "tensorstore_spec" \
            not in proc.stdout, proc.stdout


def test_a_save_interrupted_before_meta_json_moved_is_not_a_checkpoint(tmp_path, monkeypatch):
    """The arrays and their own meta file written, meta.json not yet replaced: load reads the one meta.json
    names (no fallback: nothing it names is damaged); once a later save commits, the complete orphan is the
    previous checkpoint (it is a whole snapshot)."""
    directory = tmp_path / "ckpt"
    for n in (1, 2):
        ckpt_lib.save(directory, _tree(n), {"n": n})
    real = ckpt_lib._write_json

    def stop_at_meta_json(path, data):
        if path.name == "meta.json":
            raise KeyboardInterrupt
        real(path, data)

    monkeypatch.setattr(ckpt_lib, "_write_json", stop_at_meta_json)
    with pytest.raises(KeyboardInterrupt):
        ckpt_lib.save(directory, _tree(3), {"n": 3})
    monkeypatch.undo()
    assert len(list(directory.glob("arrays-*.json"))) == 3
    restored = ckpt_lib.load(directory, _tree(0))
    assert restored.meta["n"] == 2 and not restored.skipped
    _assert_same(restored.tree, _tree(2))
    ckpt_lib.save(directory, _tree(4), {"n": 4})
    assert sorted(_kept(directory).values()) == [3, 4]


def test_an_npz_checkpoint_of_an_older_version_is_refused_clearly(tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    np.savez(old / "arrays.npz", leaf_00000=np.zeros(2))
    (old / "meta.json").write_text(json.dumps({"num_leaves": 1, "counters": {"env_steps": 400}}))
    assert ckpt_lib.exists(old)
    for call in (ckpt_lib.read_meta, lambda d: ckpt_lib.load(d, {"x": np.zeros(2)})):
        with pytest.raises(ckpt_lib.CheckpointError, match="npz checkpoint, written by an older mopa_jax"):
            call(old)


def test_an_interrupted_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    directory = tmp_path / "ckpt"
    ckpt_lib.save(directory, _tree(1), {"n": 1})
    import orbax.checkpoint as ocp

    real_save = ocp.Checkpointer.save

    def killed_mid_write(self, path, *args, **kwargs):  # what a kill leaves: orbax's partial temp folder
        tmp = Path(f"{path}.orbax-checkpoint-tmp-1")
        tmp.mkdir()
        (tmp / "partial").write_bytes(b"\0" * 100)
        raise KeyboardInterrupt

    monkeypatch.setattr(ocp.Checkpointer, "save", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        ckpt_lib.save(directory, _tree(2), {"n": 2})
    restored = ckpt_lib.load(directory, _tree(0))
    assert restored["meta"]["n"] == 1
    _assert_same(restored["tree"], _tree(1))

    monkeypatch.setattr(ocp.Checkpointer, "save", real_save)
    monkeypatch.setattr(ckpt_lib, "_write_json", lambda path, data: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):  # the arrays are written, meta.json not yet replaced
        ckpt_lib.save(directory, _tree(2), {"n": 2})
    assert ckpt_lib.load(directory, _tree(0))["meta"]["n"] == 1
    monkeypatch.undo()
    ckpt_lib.save(directory, _tree(3), {"n": 3})  # the next save clears what the interrupted ones left
    restored = ckpt_lib.load(directory, _tree(0))
    assert restored["meta"]["n"] == 3
    assert sorted(_kept(directory).values()) == [1, 3]  # the interrupted saves' folders and files are gone


def _env(devices: int = 1) -> dict:
    """A subprocess's environment: CPU JAX on `devices` fake devices, this checkout importable."""
    return dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
                PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def test_a_process_killed_mid_save_leaves_a_loadable_checkpoint(tmp_path):
    """SIGKILL a process that saves a 32 MB tree in a loop, while a save is in progress."""
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import numpy as np
        from mopa_jax.training import checkpoint as ckpt_lib
        for n in range(1000):
            ckpt_lib.save({str(tmp_path / 'ckpt')!r}, {{"x": np.full(4_000_000, n, np.float64)}}, {{"n": n}})
            print(n, flush=True)
        """)], cwd=ROOT, env=_env(), text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        saved = [int(proc.stdout.readline()) for _ in range(3)]
        start = time.perf_counter()
        proc.stdout.readline()  # one more save: its duration
        time.sleep((time.perf_counter() - start) / 2)  # halfway through the next
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, err[-3000:]
    restored = ckpt_lib.load(tmp_path / "ckpt", {"x": np.zeros(4_000_000)})
    n = restored["meta"]["n"]
    assert n >= saved[-1] and np.all(restored["tree"]["x"] == n)


RESHARD = """
import sys
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from mopa_jax.training import checkpoint as ckpt_lib

assert jax.device_count() == {devices}, jax.devices()
mesh = Mesh(np.array(jax.devices()), ("d",))
split, replicated = NamedSharding(mesh, P("d")), NamedSharding(mesh, P())
template = {{"replay": jax.ShapeDtypeStruct((8, 3), jnp.float32, sharding=split),
             "params": jax.ShapeDtypeStruct((5,), jnp.float32, sharding=replicated),
             "key": jax.device_put(jax.random.PRNGKey(0), replicated)}}
directory = sys.argv[1]
if sys.argv[2] == "save":
    tree = {{"replay": jax.device_put(jnp.arange(24.0).reshape(8, 3), split),
             "params": jax.device_put(jnp.linspace(0, 1, 5), replicated), "key": jax.random.PRNGKey(7)}}
    ckpt_lib.save(directory, tree, {{"devices": {devices}}})
else:
    tree = ckpt_lib.load(directory, template)["tree"]
    for name in ("replay", "params"):
        assert tree[name].sharding == template[name].sharding, (name, tree[name].sharding)
    assert tree["key"].sharding == replicated
    assert len(tree["replay"].addressable_shards) == {devices}
    assert tree["replay"].addressable_shards[0].data.shape == (8 // {devices}, 3)
    np.testing.assert_array_equal(tree["replay"], np.arange(24.0).reshape(8, 3))
    np.testing.assert_allclose(tree["params"], np.linspace(0, 1, 5))
    np.testing.assert_array_equal(tree["key"], jax.random.PRNGKey(7))
    print("restored on", {devices}, "devices")
"""


@pytest.mark.parametrize("saved_on, restored_on", [(1, 2), (2, 1)])
def test_restores_onto_the_templates_sharding_on_another_device_count(tmp_path, saved_on, restored_on):
    """Saved sharded over a mesh of `saved_on` fake CPU devices, restored in a fresh process whose template
    shards over `restored_on` (XLA's device count is fixed when JAX initialises: one process each)."""
    for devices, action in ((saved_on, "save"), (restored_on, "load")):
        proc = subprocess.run([sys.executable, "-c", RESHARD.format(devices=devices), str(tmp_path / "ckpt"), action],
                              cwd=ROOT, env=_env(devices), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-4000:]
    assert f"restored on {restored_on} devices" in proc.stdout

"""Files: plain data only. Round trips of checkpoints and snapshots, and refusals that name the file, for foreign,
truncated, corrupted or pickled files; a pickle is never loaded, wherever it lies."""

import json
import logging
import pickle
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from imrl_jax import files
from imrl_jax.agents.development import DevelopmentConfig, OGAHCConfig, run_development
from imrl_jax.graph.ogahc import Partition
from imrl_jax.runtime import lane_pool


class _Trap:
    """Unpickling this touches `marker`: the proof that a file was unpickled."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        import pathlib

        return (pathlib.Path.touch, (pathlib.Path(self.marker),))


def _pickle_trap(path, marker):
    path.write_bytes(pickle.dumps({"signature": None, "state": _Trap(marker)}))


@struct.dataclass
class _State:
    a: jnp.ndarray
    b: dict


def test_plain_structures_round_trip_exactly():
    part = Partition(labels=np.array([0, 0, 1]), nodes=np.zeros((3, 2), np.float32), established=np.array([0, 1]),
                     merges=np.zeros((0, 2), np.int64), merge_linkage=np.zeros(0), merge_size=np.zeros(0, np.int64),
                     prelabels=np.full(3, -1), next_id=np.int64(2), linkage="crossing", psi=-0.075,
                     min_cluster_size=40, inherited_evidence={(0, 1): 3.0}, evidence={(0, 1): 4.5},
                     skills=((0, 1), (1, 0)))
    state = {"p": [part, None], "slots": [{(0, 1): 1, (1, 0): 2}], "kept": {20_000: [{"x": np.arange(3)}]},
             "f": 0.1 + 0.2, "t": (1, "a", True), "sums": {"s": [np.float32(1.5), np.ones((2, 2), np.int32)]}}
    doc, arrays = files.encode(state)
    json.dumps(doc)  # the document is JSON
    back = files.decode(json.loads(json.dumps(doc)), arrays, {"Partition": Partition})
    p = back["p"][0]
    assert back["p"][1] is None and back["slots"] == state["slots"] and back["t"] == state["t"]
    assert back["f"] == state["f"] and list(back["kept"]) == [20_000]
    assert type(p.next_id) is np.int64 and p.next_id == 2 and p.evidence == {(0, 1): 4.5} and p.skills == part.skills
    np.testing.assert_array_equal(p.labels, part.labels)
    assert back["sums"]["s"][0].dtype == np.float32 and back["sums"]["s"][1].dtype == np.int32
    with pytest.raises(files.FileFormatError, match="Partition"):
        files.decode(doc, arrays, {}, name="x.npz")  # a class the reader did not name is never built


def test_a_checkpoint_round_trips_its_tree_and_refuses_another_run(tmp_path):
    tree = _State(a=jnp.arange(6.0).reshape(2, 3), b={"k": jnp.uint32(7) * jnp.ones(2, jnp.uint32)})
    path = tmp_path / "ck.npz"
    files.write_checkpoint(path, {"config": {"x": 1}}, {"steps": 3}, tree=tree)
    state, back = files.read_checkpoint(path, {"config": {"x": 1}}, template=tree)
    assert state == {"steps": 3}
    np.testing.assert_array_equal(back.a, tree.a)
    assert back.b["k"].dtype == np.uint32
    with pytest.raises(files.FileFormatError, match="another run"):
        files.read_checkpoint(path, {"config": {"x": 2}}, template=tree)
    other = _State(a=jnp.zeros((3, 3)), b={"k": jnp.ones(2, jnp.uint32)})
    with pytest.raises(files.FileFormatError, match=r"ck\.npz.*shape"):
        files.read_checkpoint(path, {"config": {"x": 1}}, template=other)


@pytest.mark.parametrize("damage", ["truncated", "garbage", "pickle", "object_array", "foreign_npz", "newer", "json"])
def test_damaged_or_foreign_files_are_refused_with_their_path(tmp_path, damage):
    marker = tmp_path / "unpickled"
    good = tmp_path / "good.npz"
    snap = {"option_w": np.zeros((1, 2, 4, 10, 3)), "option_offsets": np.zeros((1, 2, 10, 4)),
            **{f"table/{f}": np.zeros((1, 3)) for f in files.TABLE_FIELDS}}
    files.save_snapshot(good, snap, step=10)
    assert files.load_snapshot(good).step == 10 and files.load_snapshot(good).n_seeds == 1
    bad = tmp_path / "snapshot_10.npz"
    if damage == "truncated":
        bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    elif damage == "garbage":
        bad.write_bytes(b"\x00not a zip file at all" * 10)
    elif damage == "pickle":
        _pickle_trap(bad, marker)
    elif damage == "object_array":
        np.savez(bad, option_w=np.array([_Trap(marker)], dtype=object))
    elif damage == "foreign_npz":
        np.savez(bad, weights=np.zeros(3))
    elif damage == "newer":
        files.write_typed(bad, files.SNAPSHOT_KIND, files.SNAPSHOT_VERSION + 1, {}, snap)
    elif damage == "json":
        bad = tmp_path / "config.json"
        bad.write_text('{"config": ')
        with pytest.raises(files.FileFormatError, match="config.json"):
            files.read_json(bad)
        return
    with pytest.raises(files.FileFormatError, match="snapshot_10.npz"):
        files.load_snapshot(bad)
    assert not marker.exists()


TINY = DevelopmentConfig(total_steps=2_000, chunk_steps=1_000, window=500, capacity_nodes=64, capacity_options=8,
                         snapshot_steps=(), graph_steps=(), ogahc=OGAHCConfig(period=1_000))


def test_a_pickle_where_an_old_checkpoint_used_to_be_is_never_loaded(tmp_path, caplog):
    out = tmp_path / "run"
    out.mkdir()
    marker = tmp_path / "unpickled"
    _pickle_trap(out / "checkpoint.pkl", marker)  # the old checkpoint's name: ignored, with a warning
    caplog.set_level(logging.WARNING)
    res = run_development(TINY, seeds=[0], out=out, progress=False)
    assert not marker.exists() and "never loaded" in caplog.text
    assert res.metrics["n_nodes"].shape == (1, 2)  # it ran from the start
    # The same pickle under the new checkpoint's name is refused, naming the file, and not unpickled either.
    _pickle_trap(out / "checkpoint.npz", marker)
    (out / files.METRICS_FILE).unlink()
    with pytest.raises(files.FileFormatError, match="checkpoint.npz"):
        run_development(TINY, seeds=[0], out=out, progress=False)
    assert not marker.exists()


def test_the_lane_pool_never_loads_pickles_left_in_its_folder(tmp_path):
    from imrl_jax.agents.skill_agent import TaskConfig
    from imrl_jax.agents.skills import Capacity
    from imrl_jax.runtime.executor import InlineExecutor

    marker = tmp_path / "unpickled"
    _pickle_trap(tmp_path / "pool_old.pkl", marker)  # an earlier version's pool checkpoint: never read
    _pickle_trap(tmp_path / "pool_checkpoint.npz", marker)
    with pytest.raises(files.FileFormatError, match="pool_checkpoint.npz"):
        lane_pool.run_pool(TaskConfig(), [], Capacity(8, 2, 2, 4), InlineExecutor(), progress=False,
                           checkpoint=tmp_path / "pool_checkpoint.npz")
    assert not marker.exists()


def test_atomic_writes_leave_the_old_file_when_a_write_fails(tmp_path):
    path = tmp_path / "metrics.npz"
    files.write_npz(path, {"x": np.arange(3)})
    with pytest.raises(TypeError, match="dtype object"):
        files.write_npz(path, {"x": np.array([object()])})
    np.testing.assert_array_equal(files.read_npz(path)["x"], np.arange(3))
    assert not list(tmp_path.glob(".*.tmp")) and zipfile.is_zipfile(path)

"""Faults of results folders and files, one line per case: what each must raise or do. Nothing is lost (a run
never writes over another run's folder: its files are intact afterwards), nothing is silent (replaced, foreign,
truncated or corrupted files are refused naming the file), no compute is lost (an output path that cannot be
written raises before the first chunk), killed writes leave no temporary files behind for good, and files get the
user's umask."""

import dataclasses
import importlib.util
import json
import logging
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from configs import flat_config, task_config
from test_tasks import handmade_snapshot

from imrl_jax import files
from imrl_jax.agents import development as D
from imrl_jax.agents import protocol as PR
from imrl_jax.agents import skills as S
from imrl_jax.agents.development import DevelopmentConfig, OGAHCConfig, load_results, run_development
from imrl_jax.config import config_hash
from imrl_jax.envs.multivalley import EnvParams
from imrl_jax.runtime import development as RD
from imrl_jax.runtime import executor as EX
from imrl_jax.runtime import lane_pool as LP
from imrl_jax.runtime import lanes as L
from imrl_jax.runtime import tasks as RT
from imrl_jax.sweep import run_sweep

ROOT = Path(__file__).resolve().parents[1]
DEV = DevelopmentConfig(total_steps=2_000, chunk_steps=1_000, window=500, capacity_nodes=64, capacity_options=8,
                        snapshot_steps=(1_000, 2_000), graph_steps=(), ogahc=OGAHCConfig(period=1_000))
OTHER = dataclasses.replace(DEV, motivation="prediction_error")
SK = task_config(n_episodes=2, env=EnvParams(max_steps_in_episode=200), chunk_steps=200)
FLAT = flat_config(n_episodes=2, env=EnvParams(max_steps_in_episode=200), chunk_steps=200)
SWEEP = {"experiment": "development", "seeds": [0], "base": {"total_steps": 2_000, "chunk_steps": 1_000,
                                                             "window": 500, "snapshot_steps": [], "graph_steps": []},
         "grid": {}}


def _script(name):
    spec = importlib.util.spec_from_file_location(name.replace("/", "_"), ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


FIG7, MAIN, FIG5 = _script("paper/fig7_tasks"), _script("main"), _script("paper/fig5_fig6_development")


def contents(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dev_run(tmp_path_factory):
    """A finished development run of DEV, seed 0 (config.json, metrics.npz, run.json, two snapshots)."""
    out = tmp_path_factory.mktemp("dev") / "run"
    run_development(DEV, seeds=[0], out=out, progress=False)
    return out


@pytest.fixture(scope="module")
def task_run(tmp_path_factory):
    """A finished task-phase setting saved with its skills digest, and its snapshot."""
    base = tmp_path_factory.mktemp("tasks")
    snap = base / "snapshot_10.npz"
    files.save_snapshot(snap, handmade_snapshot(2), step=10)
    digest = S.skills_digest(snap, [0, 1], SK)
    RT.run_and_save([(SK, snap, [0, 1], "skills", base / "skills", base / "ck.npz")], progress=False)
    return base / "skills", snap, digest


@pytest.fixture
def no_compute(monkeypatch):
    """Any chunk, worker process or development run started fails the test: what must raise before compute."""

    def computed(*a, **k):
        raise AssertionError("computed before checking the output path")

    monkeypatch.setattr(D.DevelopmentAgent, "run_chunk", computed)
    monkeypatch.setattr(L.Chunk, "__call__", computed)
    monkeypatch.setattr(EX.LocalExecutor, "submit", computed)
    monkeypatch.setattr(FIG7, "run_or_load", computed)
    monkeypatch.setattr(MAIN, "develop", computed)
    monkeypatch.setattr(FIG5, "run_or_load", computed)


# ------------------------------------------------------------------------------------------------ output paths
def _bad_path(tmp_path, kind) -> Path:
    if kind == "file":
        (tmp_path / "out").write_text("a file")
        return tmp_path / "out"
    if kind == "under_a_file":
        (tmp_path / "out").write_text("a file")
        return tmp_path / "out" / "sub"
    if kind == "unwritable_fs":
        return Path("/proc/imrl-jax-test-out")
    if os.geteuid() == 0:
        pytest.skip("permissions do not bind root")
    (tmp_path / "ro").mkdir(mode=0o500)
    return tmp_path / "ro" / "out"


RUNNERS = {
    "run_development": lambda p: run_development(DEV, seeds=[0], out=p, progress=False),
    "develop_processes": lambda p: RD.develop(DEV, seeds=[0, 1], out=p, progress=False, processes=2),
    "run_or_load": lambda p: RD.run_or_load(DEV, [0], root=p, progress=False),
    "run_sweep": lambda p: run_sweep(SWEEP, p, progress=False),
    "run_and_save": lambda p: RT.run_and_save([(FLAT, None, [0], "flat", p, p / "ck.npz")], progress=False),
    "run_flat_checkpoint": lambda p: RT.run_flat(FLAT, [0], progress=False, checkpoint=p / "ck.npz"),
    "run_tasks_batch_checkpoint": lambda p: RT.run_tasks_batch(SK, [(handmade_snapshot(1), [0], [0])], ["a"],
                                                               progress=False, checkpoint=p / "ck.npz"),
    "fig7_tasks.py": lambda p: FIG7.main(["--quick", "--out", str(p)]),
    "main.py": lambda p: MAIN.main(["--out", str(p)]),
    "fig5_fig6_development.py": lambda p: FIG5.main(["--out", str(p)]),
}


@pytest.mark.parametrize("kind", ["file", "under_a_file", "unwritable_fs", "read_only_folder"])
@pytest.mark.parametrize("runner", sorted(RUNNERS))
def test_an_output_path_that_cannot_be_written_raises_before_any_compute(tmp_path, no_compute, runner, kind):
    path = _bad_path(tmp_path, kind)
    with pytest.raises((files.FileFormatError, SystemExit)) as e:
        RUNNERS[runner](path)
    msg = str(e.value) if e.type is not SystemExit else str(e.value.code)
    assert str(path) in msg and "choose another --out" in msg
    assert not list(tmp_path.rglob(".*.tmp"))  # the check leaves nothing behind


# ------------------------------------------------------------------------------------------------ data loss
def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


REFUSED = {  # a writer given a folder that holds another run: refused before any work
    "development, other config": lambda dev, t: run_development(OTHER, seeds=[0], out=dev, progress=False),
    "development, other seeds": lambda dev, t: run_development(DEV, seeds=[1], out=dev, progress=False),
    "development, other seeds and more": lambda dev, t: run_development(DEV, [0, 1], out=dev, progress=False),
    "develop over processes, other config": lambda dev, t: RD.develop(OTHER, [0, 1], out=dev, processes=2,
                                                                      progress=False),
    "save_results of another run": lambda dev, t: D.save_results(dataclasses.replace(load_results(dev), seeds=[4]),
                                                                 dev),
    "task results of other seeds": lambda dev, t: dataclasses.replace(PR.load_task_results(t[0]), seeds=[5, 6])
    .save(t[0], skills=t[2]),
    "task results of other skills": lambda dev, t: PR.load_task_results(t[0]).save(t[0], skills="0" * 40),
    "run_and_save, other config": lambda dev, t: RT.run_and_save(
        [(dataclasses.replace(SK, primitives=True), t[1], [0, 1], "skills", t[0], t[0].parent / "ck2.npz")],
        progress=False),
    "run_and_save, flat into a skills folder": lambda dev, t: RT.run_and_save(
        [(FLAT, None, [0, 1], "flat", t[0], t[0].parent / "ck3.npz")], progress=False),
    "pool setting, other skills": lambda dev, t: LP.claim_setting(SK, [0, 1], t[0], skills="1" * 40),
    "pool collect, other seeds": lambda dev, t: LP.collect(SK, "skills", [0, 1, 2], t[0], skills=t[2]),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_a_writer_refuses_a_folder_of_another_run_and_loses_nothing(dev_run, task_run, tmp_path, no_compute, case):
    dev, tasks = _copy(dev_run, tmp_path / "dev"), _copy(task_run[0], tmp_path / "tasks" / "skills")
    before = contents(tmp_path)
    with pytest.raises(files.FileFormatError, match="holds another run") as e:
        REFUSED[case](dev, (tasks, task_run[1], task_run[2]))
    assert "choose another --out" in str(e.value) and (str(dev) in str(e.value) or str(tasks) in str(e.value))
    assert contents(tmp_path) == before


@pytest.mark.parametrize("case", ["other skills", "other config", "other seeds"])
def test_figure_7_refuses_cached_settings_of_other_skills_config_or_seeds(task_run, case):
    folder, _, digest = task_run
    args = {"other skills": (SK, "2" * 40, [0, 1]), "other config": (dataclasses.replace(SK, primitives=True),
                                                                      digest, [0, 1]),
            "other seeds": (SK, digest, [0, 1, 2])}[case]
    with pytest.raises(SystemExit, match="holds another run"):
        FIG7.load_same_config(folder, *args)
    with pytest.raises(SystemExit, match="holds another run"):
        FIG7.claim(folder, args[0], args[2], args[1])
    assert FIG7.load_same_config(folder, SK, digest, [0, 1]).seeds == [0, 1]  # its own run reads


def test_a_sweep_with_other_seeds_runs_them_beside_the_old_folders(tmp_path, caplog):
    ran = []

    def run(cfg, seeds, out):
        ran.append(list(seeds))
        files.write_npz(out / files.METRICS_FILE, {"x": np.asarray(seeds)})

    exp = {"development": (DevelopmentConfig.from_dict, run)}
    caplog.set_level(logging.INFO, "imrl_jax.sweep")
    first = run_sweep(SWEEP, tmp_path, exp)
    old = contents(tmp_path)
    second = run_sweep({**SWEEP, "seeds": [1, 2]}, tmp_path, exp)
    assert ran == [[0], [1, 2]] and first != second and "skipped" not in caplog.text
    assert {k: v for k, v in contents(tmp_path).items() if k in old} == old
    assert run_sweep(SWEEP, tmp_path, exp) == first and ran == [[0], [1, 2]] and "skipped" in caplog.text
    # Seed lists of one folder name (first, last, count) are told apart by run.json: refused before any run.
    run_sweep({**SWEEP, "seeds": [0, 1, 3]}, tmp_path, exp)
    with pytest.raises(files.FileFormatError, match=r"holds another run \(seeds \[0, 1, 3\] there, \[0, 2, 3\]"):
        run_sweep({**SWEEP, "seeds": [0, 2, 3], "grid": {"window": [500, 1000]}}, tmp_path, exp)
    assert ran == [[0], [1, 2], [0, 1, 3]]


# ------------------------------------------------------------------------------------------------ replaced files
def _edit_json(path, fn):
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def _edit_npz(path, fn):
    arrays = files.read_npz(path)
    fn(arrays)
    files.write_npz(path, arrays)


REPLACED = {  # (what is done to a copy of a finished folder, the file the error names)
    "config.json of other seeds": (lambda f: _edit_json(f / "config.json", lambda d: d.update(seeds=[7])),
                                   "config.json"),
    "config.json of another config": (lambda f: _edit_json(f / "config.json", lambda d: d["config"].update(
        motivation="prediction_error") if "motivation" in d["config"] else d["config"]["protocol"].update(
        n_episodes=3)), "config.json"),
    "config.json of another run's key": (lambda f: _edit_json(f / "config.json", lambda d: d.update(
        __run__="f" * 16)), "config.json"),
    "metrics.npz of another run": (lambda f: _edit_npz(f / "metrics.npz", lambda a: a.update(
        __run__=np.asarray("e" * 16))), "metrics.npz"),
    "metrics.npz without a run key": (lambda f: _edit_npz(f / "metrics.npz", lambda a: a.pop("__run__")),
                                      "metrics.npz"),
    "run.json of another run": (lambda f: _edit_json(f / "run.json", lambda d: d.update(seeds=[9])), "run.json"),
    "metrics.npz truncated": (lambda f: (f / "metrics.npz").write_bytes((f / "metrics.npz").read_bytes()[:200]),
                              "metrics.npz"),
    "config.json corrupted": (lambda f: (f / "config.json").write_text('{"config": '), "config.json"),
    "run.json corrupted": (lambda f: (f / "run.json").write_text("[1, 2"), "run.json"),
}


def _legacy(f):  # a folder written before identity files: no run.json, no run keys
    (f / "run.json").unlink()
    _edit_json(f / "config.json", lambda d: d.pop("__run__"))
    _edit_npz(f / "metrics.npz", lambda a: a.pop("__run__"))


LEGACY = {
    "legacy metrics of other shape": (lambda f: (_legacy(f), _edit_npz(f / "metrics.npz", lambda a: a.update(
        {k: np.concatenate([v, v]) for k, v in a.items() if k in ("steps", "steps_per_episode")}))), "metrics.npz"),
    "legacy config.json of other seeds": (lambda f: (_legacy(f), _edit_json(f / "config.json", lambda d: d.update(
        seeds=[0, 1, 2]))), "metrics.npz"),
}


@pytest.mark.parametrize("case", sorted({**REPLACED, **LEGACY}))
@pytest.mark.parametrize("kind", ["development", "tasks"])
def test_a_reader_refuses_a_folder_whose_files_were_replaced_naming_the_file(dev_run, task_run, tmp_path, kind,
                                                                             case):
    src = dev_run if kind == "development" else task_run[0]
    folder = _copy(src, tmp_path / "f")
    damage, name = {**REPLACED, **LEGACY}[case]
    damage(folder)
    read = (load_results if kind == "development" else
            lambda f: PR.load_task_results(f, SK, skills=task_run[2], seeds=[0, 1]))
    with pytest.raises(files.FileFormatError) as e:
        read(folder)
    assert str(folder) in str(e.value) and ("another run" in str(e.value) or name in str(e.value))


def test_run_or_load_refuses_a_cached_folder_of_another_run(dev_run, tmp_path, no_compute):
    _copy(dev_run, tmp_path / f"{config_hash(OTHER)}-s0-0x1")  # DEV's results where OTHER's cache would be
    with pytest.raises(files.FileFormatError, match="holds another run"):
        RD.run_or_load(OTHER, [0], root=tmp_path, progress=False)
    mine = _copy(dev_run, tmp_path / f"{config_hash(DEV)}-s0-0x1")
    assert RD.run_or_load(DEV, [0], root=tmp_path, progress=False).seeds == [0]  # its own cache is read
    snap = files.load_snapshot(mine / "snapshot_2000.npz")
    assert snap.run == files.identity_key(files.read_identity(mine))
    files.save_snapshot(mine / "snapshot_2000.npz", dict(snap), 2_000, run="d" * 16)  # another run's snapshot
    with pytest.raises(files.FileFormatError, match=r"snapshot_2000\.npz was written by another run"):
        RD.run_or_load(DEV, [0], root=tmp_path, progress=False)


def test_figures_read_folders_with_and_without_identity_files(dev_run, task_run, tmp_path):
    res = load_results(dev_run)
    assert (dev_run / "run.json").exists() and res.seeds == [0]
    old = _copy(dev_run, tmp_path / "old")
    _legacy(old)
    again = load_results(old, D.run_identity(DEV, [0]))
    for k in res.metrics:
        np.testing.assert_array_equal(again.metrics[k], res.metrics[k])
    t = PR.load_task_results(task_run[0])
    assert t.steps_per_episode.shape == (2, SK.protocol.n_episodes)


# ------------------------------------------------------------------------------------------------ damaged inputs
def _damage(path: Path, how: str) -> None:
    if how == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        path.write_bytes(b"PK\x03\x04" + b"\x00garbage" * 50)


@pytest.mark.parametrize("how", ["truncated", "corrupted"])
@pytest.mark.parametrize("what", ["snapshot for run_tasks_batch", "snapshot for the pool", "development checkpoint",
                                  "task checkpoint", "pool checkpoint", "lane file"])
def test_a_damaged_snapshot_or_checkpoint_is_refused_naming_its_path(tmp_path, task_run, no_compute, what, how):
    snap = tmp_path / "snapshot_10.npz"
    shutil.copy(task_run[1], snap)
    if what.startswith("snapshot"):
        _damage(snap, how)
        call = (lambda: RT.run_tasks_batch(SK, [(snap, [0], [0])], ["a"], progress=False)) if "batch" in what else \
            (lambda: S.read_snapshot(str(snap)))
        bad = snap
    elif what == "development checkpoint":
        bad = tmp_path / "run" / "checkpoint.npz"
        files.write_identity(bad.parent, D.run_identity(DEV, [0]))
        files.write_checkpoint(bad, {"x": 1}, {"steps_done": 1000})
        _damage(bad, how)
        call = lambda: run_development(DEV, seeds=[0], out=bad.parent, progress=False)  # noqa: E731
    elif what == "task checkpoint":
        bad = tmp_path / "ck.npz"
        files.write_checkpoint(bad, {"x": 1}, {"steps": 1})
        _damage(bad, how)
        call = lambda: RT.run_flat(FLAT, [0], progress=False, checkpoint=bad)  # noqa: E731
    elif what == "pool checkpoint":
        bad = tmp_path / "pool_checkpoint.npz"
        files.write_checkpoint(bad, {"x": 1}, {"lanes": []})
        _damage(bad, how)
        call = lambda: LP.run_pool(SK, [], S.Capacity(8, 2, 2, 4), EX.InlineExecutor(), progress=False,  # noqa: E731
                                   checkpoint=bad)
    else:
        folder = tmp_path / "setting"
        LP.claim_setting(SK, [0], folder, skills="3" * 40)
        bad = folder / "lane_0.npz"
        files.write_npz(bad, {"steps_per_episode": np.ones(2), "tasks": np.zeros(2, np.int32),
                              "solved": np.ones(2, bool), "steps": np.int64(2), "core_s": np.float64(1)})
        _damage(bad, how)
        call = lambda: LP.collect(SK, "setting", [0], folder, skills="3" * 40)  # noqa: E731
    with pytest.raises(files.FileFormatError, match=re.escape(str(bad))):
        call()


# ------------------------------------------------------------------------------------------------ temporary files
def test_stray_temporary_files_of_killed_writers_are_cleaned_up_at_start(tmp_path, no_compute):
    folder = tmp_path / "run"
    folder.mkdir()
    dead = folder / ".metrics.npz.99999999.ab12cd34.tmp"  # no process has this pid
    old_style = folder / ".config.json.k2j3h4.tmp"  # tempfile.mkstemp's name, of earlier versions
    live = folder / f".snapshot_10.npz.{os.getppid()}.0000aaaa.tmp"  # a writer that still runs
    other = folder / "notes.tmp"  # not a writer's temporary name
    for p in (dead, old_style, live, other):
        p.write_bytes(b"half")
    files.claim(folder, D.run_identity(DEV, [0]))
    assert not dead.exists() and not old_style.exists() and live.exists() and other.exists()
    ck = tmp_path / "ck" / "checkpoint.npz"
    ck.parent.mkdir()
    stray = ck.parent / ".checkpoint.npz.99999999.00000000.tmp"
    stray.write_bytes(b"half")
    with pytest.raises(AssertionError, match="computed"):  # the run starts (and, here, fails at its first chunk)
        RT.run_flat(FLAT, [0], progress=False, checkpoint=ck)
    assert not stray.exists()


def test_a_failed_write_leaves_no_temporary_file_and_the_old_file(tmp_path):
    path = tmp_path / "config.json"
    files.write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        files.write_npz(tmp_path / "m.npz", {"x": np.array([object()])})
    assert files.read_json(path) == {"a": 1} and not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_files_are_written_with_the_users_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        files.write_json(tmp_path / "a.json", {"a": 1})
        files.write_npz(tmp_path / "b.npz", {"x": np.arange(3)})
        files.write_checkpoint(tmp_path / "c.npz", {"x": 1}, {"steps": 1})
        files.save_snapshot(tmp_path / "snapshot_1.npz", handmade_snapshot(1), step=1)
        files.write_identity(tmp_path / "d", D.run_identity(DEV, [0]))
    finally:
        os.umask(old)
    for p in (tmp_path / "a.json", tmp_path / "b.npz", tmp_path / "c.npz", tmp_path / "snapshot_1.npz",
              tmp_path / "d" / "run.json"):
        assert p.stat().st_mode & 0o777 == 0o666 & ~umask, p


def test_check_writable_creates_nothing(tmp_path):
    files.check_writable(tmp_path / "a" / "b")
    assert list(tmp_path.iterdir()) == [] and files.check_writable(tmp_path) == tmp_path

"""Kill -9 and resume: a real subprocess is killed (SIGKILL) in the middle of writing a file, mid-run, and the same
call started again gives every array of an uninterrupted run, bit for bit, for the development run (checkpoint
every chunk), a sweep and the task phase (flat and skill agent, checkpoint every chunk). The killed write's
temporary file is cleaned up when the run starts again. Also: the same seed twice gives the same numbers."""

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from configs import flat_config, replace, task_config
from test_tasks import handmade_snapshot

from imrl_jax import files
from imrl_jax.agents.development import DevelopmentConfig, OGAHCConfig, load_results, run_development
from imrl_jax.envs.multivalley import EnvParams
from imrl_jax.runtime import tasks as RT
from imrl_jax.sweep import run_sweep

TESTS = Path(__file__).resolve().parent

# Discovery every 1 000 steps with small clusters (tests/test_development.py's TINY, shorter): skills within the run.
DEV = DevelopmentConfig(total_steps=4_000, chunk_steps=1_000, window=500, capacity_nodes=256, capacity_options=48,
                        snapshot_steps=(2_000, 4_000), graph_steps=(2_000,),
                        ogahc=OGAHCConfig(period=1_000, min_cluster_size=5, psi=-0.2))
SWEEP = {"experiment": "development", "seeds": [0],
         "base": {"total_steps": 2_000, "chunk_steps": 1_000, "window": 500, "capacity_nodes": 256,
                  "capacity_options": 48, "snapshot_steps": [2_000], "graph_steps": [],
                  "ogahc": {"period": 1_000, "min_cluster_size": 5, "psi": -0.2}},
         "grid": {"motivation": ["novelty", "prediction_error"]}}
SKILLS = task_config(n_episodes=6, env=EnvParams(max_steps_in_episode=300), chunk_steps=150)
FLAT = flat_config(n_episodes=6, env=EnvParams(max_steps_in_episode=300), chunk_steps=150)

# The child: the n-th write of a file named `target` is killed by SIGKILL halfway (half a file under its temporary
# name, as a kill in the middle of np.savez leaves it), then the job runs.
CHILD = r"""
import os, signal, sys
sys.path.insert(0, sys.argv[1])
from imrl_jax import files
target, nth = sys.argv[3], int(sys.argv[4])
real, seen = files._atomic_write, []
def dying(path, write):
    if path.name == target:
        seen.append(path)
        if len(seen) == nth:
            files._tmp_name(path).write_bytes(b"PK\x03\x04 half a file")
            os.kill(os.getpid(), signal.SIGKILL)
    return real(path, write)
files._atomic_write = dying
import test_kill_resume as T
getattr(T, sys.argv[2])(*sys.argv[5:])
"""


def killed(job: str, target: str, nth: int, *args) -> None:
    """Run `job(*args)` of this module in a subprocess that is killed by SIGKILL at the nth write of `target`."""
    proc = subprocess.run([sys.executable, "-c", CHILD, str(TESTS), job, target, str(nth), *map(str, args)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]


def stray(folder: Path) -> list[Path]:
    return sorted(Path(folder).glob(".*.tmp"))


# ------------------------------------------------------------------------------------------------ child jobs
def dev_job(out):
    run_development(DEV, seeds=[0, 1], out=out, progress=False, checkpoint_every=1)  # a checkpoint every chunk


def sweep_job(out):
    run_sweep(SWEEP, out, progress=False)


def tasks_job(agent, snapshot, ckpt):
    run_tasks(agent, snapshot, checkpoint=ckpt, checkpoint_every_s=0.0)  # a checkpoint every chunk


def run_tasks(agent, snapshot, **kw):
    if agent == "flat":
        return RT.run_flat(FLAT, seeds=[0, 1], progress=False, **kw)
    return RT.run_tasks_batch(SKILLS, [(snapshot, [0, 1], [0, 1])], ["a"], progress=False, **kw)[0]


# ------------------------------------------------------------------------------------------------ comparisons
def assert_same_development(a, b):
    for group in ("metrics", "per_skill"):
        x, y = getattr(a, group), getattr(b, group)
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=f"{group}/{k}")
    np.testing.assert_array_equal(a.steps, b.steps)
    np.testing.assert_array_equal(a.chunk_steps, b.chunk_steps)
    assert a.final_skills == b.final_skills and a.seeds == b.seeds
    assert a.graphs.keys() == b.graphs.keys()
    for step in a.graphs:
        for ra, rb in zip(a.graphs[step], b.graphs[step], strict=True):
            assert ra.keys() == rb.keys()
            for k in ra:
                np.testing.assert_array_equal(ra[k], rb[k], err_msg=f"graph {step} {k}")


def assert_same_snapshots(folder_a, folder_b, steps):
    for step in steps:
        a, b = (files.load_snapshot(f / f"snapshot_{step}.npz") for f in (folder_a, folder_b))
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"snapshot {step} {k}")


def assert_same_tasks(a, b):
    for name in ("steps_per_episode", "tasks", "solved"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.total_steps == b.total_steps and a.seeds == b.seeds


# ------------------------------------------------------------------------------------------------ tests
def test_a_development_run_killed_mid_write_resumes_to_the_uninterrupted_run(tmp_path):
    out, ref = tmp_path / "killed", tmp_path / "straight"
    killed("dev_job", "checkpoint.npz", 3, out)  # killed writing the 3rd checkpoint: the 2nd is on disk
    assert (out / "checkpoint.npz").exists() and not files.is_finished(out) and stray(out)
    assert files.read_identity(out)["seeds"] == [0, 1]  # the identity was written first
    resumed = run_development(DEV, seeds=[0, 1], out=out, progress=False, checkpoint_every=1)
    straight = run_development(DEV, seeds=[0, 1], out=ref, progress=False)
    assert_same_development(resumed, straight)
    assert_same_development(load_results(out), straight)
    assert_same_snapshots(out, ref, DEV.snapshot_steps)
    assert not stray(out) and not (out / "checkpoint.npz").exists()


def test_a_sweep_killed_mid_write_resumes_to_the_uninterrupted_sweep(tmp_path):
    killed("sweep_job", "metrics.npz", 2, tmp_path / "a")  # the second config killed writing its metrics
    folders = sorted((tmp_path / "a" / "development").iterdir())
    done = [f for f in folders if files.is_finished(f)]
    assert len(folders) == 2 and len(done) == 1
    before = {p.name: p.stat().st_mtime_ns for p in done[0].iterdir()}
    assert any(stray(f) for f in folders)
    resumed = run_sweep(SWEEP, tmp_path / "a", progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in done[0].iterdir()} == before  # the finished one was not rerun
    straight = run_sweep(SWEEP, tmp_path / "b", progress=False)
    assert [f.name for f in resumed] == [f.name for f in straight]
    for fa, fb in zip(resumed, straight, strict=True):
        assert_same_development(load_results(fa), load_results(fb))
        assert_same_snapshots(fa, fb, [2_000])
        assert not stray(fa)


@pytest.mark.parametrize("agent", ["flat", "skills"])
def test_a_task_phase_killed_mid_write_resumes_to_the_uninterrupted_run(tmp_path, agent):
    snapshot = tmp_path / "snapshot_10.npz"
    files.save_snapshot(snapshot, handmade_snapshot(2), step=10)
    ckpt = tmp_path / "run" / "checkpoint.npz"
    killed("tasks_job", "checkpoint.npz", 2, agent, snapshot, ckpt)  # killed writing the 2nd checkpoint
    assert ckpt.exists() and stray(ckpt.parent)
    resumed = run_tasks(agent, snapshot, checkpoint=ckpt)
    assert not ckpt.exists() and not stray(ckpt.parent)
    straight = run_tasks(agent, snapshot)
    assert straight.total_steps > 2 * 150  # the kill came mid-run
    assert_same_tasks(resumed, straight)


def test_the_same_seed_twice_gives_the_same_numbers(tmp_path):
    cfg = replace(DEV, total_steps=2_000, snapshot_steps=(), graph_steps=())
    assert_same_development(run_development(cfg, seeds=[3], progress=False),
                            run_development(cfg, seeds=[3], progress=False))
    snap = handmade_snapshot(2)
    for agent in ("flat", "skills"):
        assert_same_tasks(run_tasks(agent, snap), run_tasks(agent, snap))


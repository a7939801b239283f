"""An interrupted octopus developmental period, task phase or flat run continues from its checkpoint and ends with
the numbers of an uninterrupted run; another run's checkpoint is refused, a damaged one named."""

import dataclasses
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax import files
from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig, OctopusSkillConfig, OctopusTaskConfig
from imrl_jax.agents.octopus_development import CHECKPOINT_FILE, run_octopus_development
from imrl_jax.agents.octopus_flat import OctopusFlatConfig, run_flat
from imrl_jax.agents.octopus_skill_agent import OctopusSkillAgent
from imrl_jax.envs.octopus import OctopusArm
from imrl_jax.graph.ifige import IFIGE, IFIGEConfig, _radii
from imrl_jax.graph.ogahc import Partition
from imrl_jax.learn import es_online, linear, options
from imrl_jax.motivation.novelty import NoveltyConfig


class Interrupt(Exception):
    pass


def _stop_after(n):
    calls = []

    def progress(*_):
        calls.append(1)
        if len(calls) >= n:
            raise Interrupt
    return progress


def _lanes():
    """Two lanes on target C over a small hand-made skill table (two clusters, skills both ways)."""
    env = OctopusArm()
    obs, _ = env.reset(jax.random.PRNGKey(0), env.developmental_params())
    rng = np.random.default_rng(0)
    nodes = np.asarray(obs, np.float64)[None] + rng.normal(0.0, 1.0, (12, env.obs_dim))
    table, _ = options.build(nodes, np.repeat([0, 1], 6), [(0, 1), (1, 0)], None, 16, 4)
    params = OctopusSkillConfig().es_params  # the task lanes advance their ES with the skills' config
    n_w = linear.n_policy_params(env.obs_dim, env.action_dim)
    es0 = jax.vmap(lambda k: es_online.init(k, jnp.zeros(n_w), params))(jax.random.split(jax.random.PRNGKey(3), 4))
    agent = OctopusSkillAgent(OctopusTaskConfig(n_episodes=3, max_steps=12, chunk_steps=10, targets=("C",)))
    lanes, tables = agent.init_lanes([(table, es0)] * 2, ["C", "C"], [5, 6])
    return agent, lanes, tables


def test_task_lanes_resume_equals_an_uninterrupted_run(tmp_path):
    agent, lanes, tables = _lanes()
    straight = agent.run(lanes, tables)
    ckpt = tmp_path / "lanes_checkpoint.npz"
    sig = {"run": "test"}
    with pytest.raises(Interrupt):
        agent.run(lanes, tables, progress=_stop_after(2), checkpoint=ckpt, signature=sig, checkpoint_every_s=0.0)
    assert ckpt.exists()
    mid = files.read_checkpoint(ckpt, sig, template=lanes)[1]
    assert int(np.min(mid.episodes)) < 3 <= int(np.min(straight.episodes))  # written part-way
    with pytest.raises(files.FileFormatError, match="another run"):
        agent.run(lanes, tables, checkpoint=ckpt, signature={"run": "other"})
    resumed = agent.run(lanes, tables, checkpoint=ckpt, signature=sig, checkpoint_every_s=0.0)
    assert not ckpt.exists()
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(np.min(resumed.episodes)) == 3


def test_flat_resume_equals_an_uninterrupted_run(tmp_path):
    cfg = OctopusFlatConfig(n_episodes=12, max_steps=4, mu=2, lam=3)
    straight = run_flat(cfg, ["A"], [0, 1])
    ckpt = tmp_path / "flat_checkpoint.npz"
    with pytest.raises(Interrupt):
        run_flat(cfg, ["A"], [0, 1], progress=_stop_after(2), checkpoint=ckpt, checkpoint_every_s=0.0)
    state, _ = files.read_checkpoint(ckpt, None)
    assert state["generations"] == 2
    with pytest.raises(files.FileFormatError, match="another run"):
        run_flat(cfg, ["B"], [0, 1], checkpoint=ckpt)
    resumed = run_flat(cfg, ["A"], [0, 1], checkpoint=ckpt, checkpoint_every_s=0.0)
    assert not ckpt.exists()
    for k in ("returns", "lengths", "best"):
        np.testing.assert_array_equal(straight[k], resumed[k])
    assert resumed["returns"].shape == (2, 12)


# Four chunks: 300 without a discovery, 600 with one and a snapshot, 900, 1200 with a discovery constrained by the
# partition of 600 and the last snapshot.
DEV = OctopusDevelopmentConfig(
    total_steps=1_200, chunk_steps=300, discovery_period=600, snapshot_steps=(600, 1_200), min_cluster_size=3,
    capacity_nodes=256, capacity_options=8, skills=OctopusSkillConfig(mu=2, lam=3, n_evals=2),
    novelty=NoveltyConfig(b=1.0, capacity=64), ifige=IFIGEConfig(alpha=0.25, zeta=3.5),  # ~130 nodes at 1 200
)
SEEDS = [0, 1]
NOT_NUMBERS = ("timings", "device_steps_per_s", "run")  # what differs between runs of the same numbers


def _numbers(summary):
    return {k: v for k, v in summary.items() if k not in NOT_NUMBERS}


def _assert_same_folders(a, b):
    """Every array of metrics.npz and the snapshots, and summary.json but its timings, equal."""
    names = sorted(p.name for p in a.glob("*.npz"))
    assert names == sorted(p.name for p in b.glob("*.npz")) == ["metrics.npz", "snapshot_1200.npz", "snapshot_600.npz"]
    for name in names:
        x, y = files.read_npz(a / name), files.read_npz(b / name)
        assert sorted(x) == sorted(y), name
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=f"{name}: {k}")
    assert _numbers(files.read_json(a / "summary.json")) == _numbers(files.read_json(b / "summary.json"))


def test_development_resume_equals_an_uninterrupted_run(tmp_path):
    """Stopped after its third chunk, the run continues from the checkpoint written there and ends with every array
    and number of an uninterrupted run; the same call on the finished folder reads it instead of running. Other
    runs' checkpoints are refused naming what differs, damaged ones naming the file (one test: the development
    compiles once)."""
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    ref = run_octopus_development(DEV, SEEDS, out=straight, progress=False)
    assert not (straight / CHECKPOINT_FILE).exists()
    assert max(p["n_skills"] for p in ref["per_seed"]) >= 1  # the discoveries made skills: the resume covers them
    assert any(sum(p["es_evaluations"].values()) for p in ref["per_seed"])

    steps = []

    def stop_at_900(info):
        steps.append(info["step"])
        if info["step"] == 900:
            raise Interrupt

    with pytest.raises(Interrupt):
        run_octopus_development(DEV, SEEDS, out=stopped, progress=False, callback=stop_at_900, checkpoint_every_s=0.0)
    ckpt = stopped / CHECKPOINT_FILE
    state, _ = files.read_checkpoint(ckpt, None, classes={"Partition": Partition})
    assert steps == [300, 600, 900] and state["steps_done"] == 900
    assert not (stopped / files.METRICS_FILE).exists() and (stopped / "snapshot_600.npz").exists()
    _check_foreign_and_damaged_checkpoints(tmp_path, ckpt)

    steps.clear()
    res = run_octopus_development(DEV, SEEDS, out=stopped, progress=False, callback=steps.append)
    assert [s["step"] for s in steps] == [1_200]  # only the last chunk ran
    assert not ckpt.exists()
    assert _numbers(res) == _numbers(ref)
    _assert_same_folders(straight, stopped)

    mtime = (straight / files.METRICS_FILE).stat().st_mtime_ns
    again = run_octopus_development(DEV, SEEDS, out=straight, progress=False, callback=steps.append)
    assert len(steps) == 1 and (straight / files.METRICS_FILE).stat().st_mtime_ns == mtime  # nothing ran
    stored = files.read_json(straight / "summary.json")
    assert stored.pop(files.RUN_KEY) == files.identity_key(files.read_identity(straight))
    assert again == stored and files.RUN_KEY not in again
    assert again["timings"] == ref["timings"] and _numbers(again) == _numbers(ref)


def _check_foreign_and_damaged_checkpoints(tmp_path, ckpt):
    """The checkpoint of the run stopped at 900 in folders of other runs, and damaged copies of it in a folder of
    its own run: each refused with FileFormatError, nothing run, the checkpoint kept."""
    other = dataclasses.replace(DEV, psi=2.0)
    for name, config, seeds, what in (("psi", other, SEEDS, r"psi \(3\.0 there, 2\.0 here\)"),
                                      ("seeds", DEV, [0, 2], r"seeds \[0, 1\] there, \[0, 2\] here")):
        folder = tmp_path / f"other_{name}"
        folder.mkdir()
        shutil.copy(ckpt, folder / CHECKPOINT_FILE)
        with pytest.raises(files.FileFormatError, match=f"checkpoint of another run .*{what}"):
            run_octopus_development(config, seeds, out=folder, progress=False)
        assert (folder / CHECKPOINT_FILE).exists() and not (folder / files.METRICS_FILE).exists()
    blob = ckpt.read_bytes()
    snapshot = (ckpt.parent / "snapshot_600.npz").read_bytes()
    for name, data, what in (("truncated", blob[: len(blob) // 2], "truncated or corrupted npz"),
                             ("garbage", b"not an npz file at all", "truncated or corrupted|not a plain npz"),
                             ("snapshot", snapshot, "development_snapshot.* file, not a imrl-jax checkpoint")):
        folder = tmp_path / f"damaged_{name}"
        folder.mkdir()
        (folder / CHECKPOINT_FILE).write_bytes(data)
        with pytest.raises(files.FileFormatError, match=f"{CHECKPOINT_FILE}.*({what})"):
            run_octopus_development(DEV, SEEDS, out=folder, progress=False)
        assert not (folder / files.METRICS_FILE).exists()


def test_ifige_checkpoint_arrays_restore_the_state_exactly():
    """checkpoint_arrays keeps what to_arrays leaves out: the cached radii (upper bounds after hand-overs, here
    not the exact ones from_arrays would recompute) and the capacity bucket; the graph read back continues bit for
    bit."""
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(0.0, 0.03, (1_500, 3)), axis=0)
    g = IFIGE(3, 0.25, 0.3, 25, capacity=4_096, n_actions=1)
    g.update(x[:1_000], None, x[1:1_001])
    arrays = g.checkpoint_arrays()
    assert np.any(arrays["node_r2"] != _radii(arrays["ex_time"], arrays["ex_d2"]))
    h = IFIGE.from_arrays(arrays)

    def assert_same_state():
        for (path, u), v in zip(jax.tree_util.tree_leaves_with_path(g.state), jax.tree.leaves(h.state), strict=True):
            np.testing.assert_array_equal(np.asarray(u), np.asarray(v), err_msg=jax.tree_util.keystr(path))

    assert_same_state()
    g.update(x[1_000:-1], None, x[1_001:])
    h.update(x[1_000:-1], None, x[1_001:])
    assert_same_state()

"""The developmental period end to end, on small budgets."""

import dataclasses
import json

import numpy as np
import pytest

from imrl_jax.agents.development import (
    DevelopmentConfig,
    OGAHCConfig,
    chunk_rate,
    load_results,
    run_development,
)
from imrl_jax.config import with_overrides
from imrl_jax.files import load_snapshot
from imrl_jax.runtime.development import develop
from imrl_jax.sweep import expand, read_sweep, run_sweep

# Small budgets: discovery every 1 000 steps with small clusters, so that skills appear within a few thousand
# steps; everything else keeps the paper's values.
TINY = DevelopmentConfig(
    total_steps=6_000,  # skills appear after 2 000-4 000 steps; the rest lets them be chosen
    chunk_steps=1_000,
    window=500,
    capacity_nodes=256,
    capacity_options=48,
    snapshot_steps=(2_000, 6_000),
    graph_steps=(2_000,),
    # A high merge threshold splits valley 0 into several small clusters: skills within a few thousand steps.
    ogahc=OGAHCConfig(period=1_000, min_cluster_size=5, psi=-0.2),
)


@pytest.fixture(scope="module")
def novelty_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("dev_novelty")
    return run_development(TINY, seeds=[0, 1], out=out, progress=False)


def test_metrics_shapes_and_ranges(novelty_run):
    res = novelty_run
    n_win = TINY.total_steps // TINY.window
    n_chunk = TINY.total_steps // TINY.chunk_steps
    for name in ("success_ratio", "explore_share", "explore_time_share", "intrinsic_reward", "n_choices"):
        assert res.metrics[name].shape == (2, n_win), name
    for name in ("n_skills", "n_nodes", "n_clusters", "n_installed"):
        assert res.metrics[name].shape == (2, n_chunk), name
    # Every skill held at the end was installed in some chunk (slots keep a skill while its identity persists).
    assert np.all(res.metrics["n_installed"].sum(axis=1) >= res.metrics["n_skills"][:, -1])
    assert np.array_equal(res.steps, np.arange(1, n_win + 1) * TINY.window)
    sr = res.metrics["success_ratio"]
    assert np.all((sr[np.isfinite(sr)] >= 0) & (sr[np.isfinite(sr)] <= 1))
    es = res.metrics["explore_time_share"]
    assert np.all((es >= 0) & (es <= 1))
    # Before the first discovery only the exploration option exists: every choice explores.
    first = res.metrics["explore_share"][:, : TINY.ogahc.period // TINY.window]
    assert np.all(first[np.isfinite(first)] == 1.0)
    # Novelty rewards are bounded: -k <= r <= 0 per step.
    r = res.metrics["intrinsic_reward"]
    assert np.all(r <= 0) and np.all(r >= -TINY.novelty.k * TINY.window)
    # The graph grows monotonically (IFIGE never deletes nodes).
    assert np.all(np.diff(res.metrics["n_nodes"], axis=1) >= 0)


def test_discovery_installs_and_runs_skills(novelty_run):
    res = novelty_run
    assert max(len(s) for s in res.final_skills) > 0, "no skill was discovered in the tiny run"
    assert res.metrics["n_skills"][:, -1].tolist() == [len(s) for s in res.final_skills]
    # Skills that exist get chosen: some choice went to a slot other than exploration.
    assert res.per_skill["choices"][:, :, 1:].sum() > 0
    # Successes and failures are only ever counted for skill slots, never for the exploration option.
    assert res.per_skill["successes"][:, :, 0].sum() == 0 and res.per_skill["failures"][:, :, 0].sum() == 0
    # Every skill is a pair of different clusters.
    for sk in res.final_skills:
        assert all(a != b for a, b in sk)


def test_results_folder_roundtrip_and_snapshots(novelty_run):
    res = novelty_run
    loaded = load_results(res.folder)
    assert loaded.config == TINY
    for k, v in res.metrics.items():
        np.testing.assert_array_equal(loaded.metrics[k], v)
    meta = json.loads((res.folder / "config.json").read_text())
    assert "jax" in meta["run"] and "git" in meta["run"]
    snap = load_snapshot(res.folder / f"snapshot_{TINY.total_steps}.npz")  # the last one: the final skills
    assert snap["option_w"].shape[:2] == (2, TINY.capacity_options)
    assert snap["table/option_valid"].shape == (2, TINY.capacity_options)
    for i in range(2):
        n_valid = int(snap["table/option_valid"][i].sum()) - 1  # minus the exploration option
        assert n_valid == len(res.final_skills[i])
    assert 2_000 in loaded.graphs and len(loaded.graphs[2_000]) == 2


def test_same_seed_twice_and_seed_alone_equals_batch(novelty_run):
    again = run_development(TINY, seeds=[1], progress=False)
    for k, v in novelty_run.metrics.items():
        np.testing.assert_array_equal(again.metrics[k][0], v[1], err_msg=k)


def test_prediction_error_motivation_runs_with_intra_option_learning():
    cfg = with_overrides(TINY, ["motivation=prediction_error", "total_steps=2000", "snapshot_steps=[]",
                                "options.intra_option=true"])
    assert cfg.options.intra_option and cfg.motivation == "prediction_error" and cfg.snapshot_steps == ()
    res = run_development(cfg, seeds=[0], progress=False)
    r = res.metrics["intrinsic_reward"]
    # r = -1 + tanh(...) lies in [-1, 0) per step.
    assert np.all(r <= 0) and np.all(r >= -cfg.window)
    assert res.metrics["n_nodes"][0, -1] > 1


def test_skills_learn_by_q_lambda_when_asked():
    cfg = with_overrides(TINY, ["snapshot_steps=[]", "graph_steps=[]"])
    one_step = run_development(cfg, seeds=[1], progress=False)  # seed 1 chooses skills within the 6 000 steps
    lam = run_development(with_overrides(cfg, ["options.trace_lambda=0.9"]), seeds=[1], progress=False)
    # The same seed explores identically until a skill first runs and learns; from then on the runs differ.
    assert lam.per_skill["choices"][:, :, 1:].sum() > 0
    a, b = one_step.per_skill["choices"], lam.per_skill["choices"]
    first_skill = int(np.flatnonzero(a[0, :, 1:].sum(axis=1) > 0)[0])
    np.testing.assert_array_equal(a[:, :first_skill], b[:, :first_skill])
    assert not all(np.array_equal(one_step.metrics[k], lam.metrics[k], equal_nan=True) for k in lam.metrics)
    with pytest.raises(ValueError, match="intra_option"):
        with_overrides(cfg, ["options.trace_lambda=0.9", "options.intra_option=true"])


def test_bad_config_errors():
    with pytest.raises(ValueError, match="unknown motivation"):
        DevelopmentConfig(motivation="curiosity")
    with pytest.raises(ValueError, match="must divide"):
        DevelopmentConfig(chunk_steps=3_000)
    with pytest.raises(ValueError, match="unknown DevelopmentConfig key"):
        DevelopmentConfig.from_dict({"total_step": 10})
    with pytest.raises(ValueError, match="unknown key 'init_valu'"):
        with_overrides(TINY, ["options.init_valu=0"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        with_overrides(TINY, ["options.init_value"])
    with pytest.raises(TypeError, match="total_steps"):
        with_overrides(TINY, ["total_steps=many"])
    assert with_overrides(TINY, ["options.init_value=0"]).options.init_value == 0.0
    assert with_overrides(TINY, ["options.gamma=0.999"]).options.gamma == 0.999
    with pytest.raises(ValueError, match="options.gamma"):
        with_overrides(TINY, ["options.gamma=1.5"])
    with pytest.raises((ValueError, RuntimeError), match="capacity"):
        run_development(dataclasses.replace(TINY, capacity_nodes=16, snapshot_steps=()), seeds=[0, 1],
                        progress=False)


def test_a_discovery_call_ends_the_running_option_as_rechoice_says():
    """"always": every seed chooses anew; "changed": only where the running slot got a new skill, lost its skill or
    had ended anyway; c(s) is read off the new table. Nothing else of the state changes."""
    import jax
    import jax.numpy as jnp

    from imrl_jax.agents.development import DevelopmentAgent
    from imrl_jax.learn import options

    nodes = np.array([[0.2, 0.2, 0.5, 0.5], [0.8, 0.2, 0.5, 0.5]], np.float32)
    table, _ = options.build(nodes, np.array([0, 1]), [(0, 1), (1, 0)], capacity_nodes=8, capacity_options=4)
    tables = options.stack([table] * 4)
    fresh = np.zeros((4, 4), bool)
    fresh[1, 1] = True  # seed 1's running slot got a new skill
    fresh[3, 2] = True  # another slot of seed 3
    running = jnp.array([1, 1, 3, 2])  # seed 2's slot 3 holds no skill
    want_changed = [False, True, True, True]
    for rechoice, want in (("always", [True] * 4), ("changed", want_changed)):
        agent = DevelopmentAgent(dataclasses.replace(TINY, capacity_options=4, rechoice=rechoice))
        st = agent.init_batch([0, 1, 2, 3])
        st = st.replace(option=running, need_choice=jnp.array([False, False, False, True]),
                        s=jnp.asarray(np.repeat(nodes[:1] + 0.01, 4, axis=0)))
        new = agent.reset_slots(st, fresh, tables)
        assert np.asarray(new.need_choice).tolist() == want, rechoice
        assert np.array_equal(np.asarray(new.option), np.asarray(running))
        if rechoice == "changed":
            assert np.asarray(new.cluster).tolist() == [0] * 4  # the state lies at node 0 of cluster 0
        # fresh slots restart from the initial values; the others keep theirs
        w_fresh = np.asarray(new.option_w)[1, 1]
        assert np.allclose(w_fresh, TINY.options.init_value / TINY.options.n_tilings)
        assert np.array_equal(np.asarray(new.option_w)[0], np.asarray(st.option_w)[0])
        jax.block_until_ready(new)
    with pytest.raises(ValueError, match="rechoice must be one of always, changed"):
        dataclasses.replace(TINY, rechoice="never")


def test_graph_transitions_exploration_feeds_ifige_only_the_exploration_steps(monkeypatch):
    """With graph_transitions="exploration" each IFIGE update gets exactly the chunk's exploration steps of its
    seed (metrics' explore_time_share × window, summed per chunk)."""
    from imrl_jax.graph.ifige import IFIGE

    seen = []
    real = IFIGE.update

    def counting(self, states, actions, next_states):
        seen.append((id(self), len(states)))
        return real(self, states, actions, next_states)

    monkeypatch.setattr(IFIGE, "update", counting)
    cfg = dataclasses.replace(TINY, graph_transitions="exploration")
    res = run_development(cfg, seeds=[0, 1], progress=False)
    owners = list(dict.fromkeys(o for o, _ in seen))
    per_seed = np.array([[n for o, n in seen if o == own] for own in owners])  # (seeds, chunks) in seed order
    explore = res.metrics["explore_time_share"] * TINY.window
    want = explore.reshape(2, -1, TINY.chunk_steps // TINY.window).sum(axis=2)
    np.testing.assert_allclose(per_seed, want)
    assert per_seed.min() < TINY.chunk_steps  # the skills ran, so some steps were left out
    assert res.metrics["n_nodes"][:, -1].min() >= 1
    with pytest.raises(ValueError, match="graph_transitions must be one of all, exploration"):
        dataclasses.replace(TINY, graph_transitions="skills")


def test_sweep_resume_equals_uninterrupted(tmp_path):
    spec_file = tmp_path / "sweep.toml"
    spec_file.write_text(
        'experiment = "development"\nseeds = [0]\n[base]\ntotal_steps = 2000\nchunk_steps = 1000\nwindow = 500\n'
        "capacity_nodes = 256\ncapacity_options = 48\nsnapshot_steps = []\ngraph_steps = []\n"
        "[base.ogahc]\nperiod = 1000\nmin_cluster_size = 5\npsi = -0.2\n"
        '[grid]\nmotivation = ["novelty", "prediction_error"]\n'
    )
    spec = read_sweep(spec_file)
    assert len(expand(spec)) == 2

    # An interrupted sweep: the second config is killed mid-run.
    calls = []

    def make(d):
        return DevelopmentConfig.from_dict(d)

    def run_then_die(cfg, seeds, out):
        calls.append(cfg.motivation)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return run_development(cfg, seeds, out=out, progress=False)

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path / "a", {"development": (make, run_then_die)}, progress=False)
    first_folder = sorted((tmp_path / "a" / "development").iterdir())
    before = {f.name: (f / "metrics.npz").stat().st_mtime_ns for f in first_folder if (f / "metrics.npz").exists()}
    assert len(before) == 1

    # Started again: the finished config is skipped (not rerun), the other one runs.
    resumed = run_sweep(spec, tmp_path / "a", progress=False)
    for f in resumed:
        if f.name in before:
            assert (f / "metrics.npz").stat().st_mtime_ns == before[f.name]
    straight = run_sweep(spec, tmp_path / "b", progress=False)
    assert [f.name for f in resumed] == [f.name for f in straight]
    for fa, fb in zip(resumed, straight, strict=True):
        ra, rb = load_results(fa), load_results(fb)
        for k in ra.metrics:
            np.testing.assert_array_equal(ra.metrics[k], rb.metrics[k], err_msg=k)


def test_sweep_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('experiment = "development"\nseed = [0]\n')
    with pytest.raises(ValueError, match="unknown sweep key"):
        read_sweep(bad)
    bad.write_text('experiment = "development"\n[grid]\nmotivation = "novelty"\n')
    with pytest.raises(ValueError, match="non-empty list"):
        read_sweep(bad)


def test_option_labels_absorb_fragments_into_nearest_established_cluster():
    from types import SimpleNamespace

    from imrl_jax.agents.development import option_labels

    rng = np.random.default_rng(0)
    nodes = rng.random((40, 4))
    labels = rng.choice([3, 7, 9], size=40)  # 3 and 7 established, 9 a fragment
    p = SimpleNamespace(labels=labels, established=np.array([3, 7]))
    out = option_labels(p, nodes, absorb=True)
    est = np.isin(labels, [3, 7])
    np.testing.assert_array_equal(out[est], labels[est])  # established nodes keep their identity
    for i in np.flatnonzero(~est):  # plain reference: the identity of the nearest established node
        d = [np.sum((nodes[i] - nodes[j]) ** 2) if est[j] else np.inf for j in range(40)]
        assert out[i] == labels[int(np.argmin(d))]
    np.testing.assert_array_equal(option_labels(p, nodes, absorb=False), labels)
    none = SimpleNamespace(labels=labels, established=np.array([], np.int64))
    np.testing.assert_array_equal(option_labels(none, nodes), labels)  # nothing to absorb into


def test_interrupted_run_resumes_from_its_checkpoint_and_equals_uninterrupted(novelty_run, tmp_path):
    out = tmp_path / "run"

    def die_at_3000(info):
        if info["step"] == 3_000:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_development(TINY, seeds=[0, 1], out=out, progress=False, callback=die_at_3000, checkpoint_every=1_000)
    assert (out / "checkpoint.npz").exists() and not (out / "metrics.npz").exists()
    other = dataclasses.replace(TINY, motivation="prediction_error")
    with pytest.raises(ValueError, match="another run"):
        run_development(other, seeds=[0, 1], out=out, progress=False)

    seen = []
    res = run_development(TINY, seeds=[0, 1], out=out, progress=False, callback=lambda i: seen.append(i["step"]))
    # only the chunks after the checkpoint (written at 3 000) ran again
    assert seen == list(range(4_000, TINY.total_steps + 1, TINY.chunk_steps))
    assert not (out / "checkpoint.npz").exists()
    for k in novelty_run.metrics:
        np.testing.assert_array_equal(res.metrics[k], novelty_run.metrics[k], err_msg=k)
    assert res.final_skills == novelty_run.final_skills


def test_processes_split_the_seeds_and_merge_to_the_same_run(novelty_run, tmp_path):
    """Two single-threaded processes of one seed each give the one-process run: metrics, graphs, skills and every
    snapshot array identical; the parts' folders are gone and their timings kept."""
    out = tmp_path / "split"
    res = develop(TINY, seeds=[0, 1], out=out, progress=False, processes=2)
    assert res.seeds == novelty_run.seeds and res.final_skills == novelty_run.final_skills
    for group in ("metrics", "per_skill"):
        a, b = getattr(res, group), getattr(novelty_run, group)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{group}/{k}")
    assert res.graphs.keys() == novelty_run.graphs.keys()
    for step, recs in res.graphs.items():
        for mine, ref in zip(recs, novelty_run.graphs[step], strict=True):
            for k in ref:
                np.testing.assert_array_equal(mine[k], ref[k], err_msg=f"graph {step} {k}")
    for step in TINY.snapshot_steps:
        mine = load_snapshot(out / f"snapshot_{step}.npz")
        ref = load_snapshot(novelty_run.folder / f"snapshot_{step}.npz")
        assert mine.keys() == ref.keys()
        for k in ref:
            np.testing.assert_array_equal(mine[k], ref[k], err_msg=f"snapshot {step} {k}")
    assert not (out / "parts").exists()
    again = load_results(out)
    assert [p["n_seeds"] for p in again.timings["parts"]] == [1, 1]
    timed = TINY.total_steps - TINY.chunk_steps  # the first chunk compiles
    assert chunk_rate(novelty_run) == pytest.approx(2 * timed / novelty_run.timings["chunks_s"])
    assert chunk_rate(again) == pytest.approx(sum(timed / p["chunks_s"] for p in again.timings["parts"]))
    np.testing.assert_array_equal(again.metrics["success_ratio"], novelty_run.metrics["success_ratio"])
    with pytest.raises(ValueError, match="processes must be a positive int"):
        develop(TINY, seeds=[0, 1], processes=0)
    with pytest.raises(ValueError, match="callback"):
        develop(TINY, seeds=[0, 1], processes=2, callback=print)


def test_a_larger_layout_builds_its_graph_in_per_valley_coordinates(tmp_path):
    """3 × 3 valleys: capacities grow with the layout, IFIGE sees the scaled states ⊙ the graph scale (positions
    per valley, then the weights), the snapshot's tables carry that scale, the kept graph is in the scaled state,
    and the device's nearest cluster is the weighted nearest node; graph_scale "layout" drops the per-valley part."""
    from imrl_jax.envs.multivalley import MultiValley

    cfg = dataclasses.replace(TINY, n_valleys=3, total_steps=3_000, snapshot_steps=(3_000,), graph_steps=(2_000,))
    assert (cfg.node_capacity, cfg.option_capacity) == (576, 108)
    pos, vel = cfg.graph_weights
    w = MultiValley(3).graph_scale * np.array([pos, pos, vel, vel], np.float32)
    np.testing.assert_allclose(w, [2.1, 2.1, 0.7, 0.7], rtol=1e-6)  # 3/2 per valley, then the default weights
    np.testing.assert_array_equal(cfg.graph_scale_vector(), w)
    first = {}

    def look(info):  # the first chunk: its transitions (the agent's scaled states) and the graph they built
        if not first:
            arr = info["graphs"][0].to_arrays()
            first.update(s=np.asarray(info["transitions"][0][0]), ex=arr["ex_s"][arr["ex_time"] >= 0])

    res = run_development(cfg, seeds=[0], out=tmp_path / "v", progress=False, callback=look)
    assert len(first["ex"]) >= 25
    # every exemplar IFIGE holds is one of the chunk's states ⊙ graph_scale, not the state itself
    d_scaled = np.abs(first["ex"][:, None, :] - (first["s"] * w)[None]).max(-1).min(1)
    d_plain = np.abs(first["ex"][:, None, :] - first["s"][None]).max(-1).min(1)
    assert d_scaled.max() < 1e-6 and np.median(d_plain) > 1e-3
    snap = load_snapshot(tmp_path / "v" / "snapshot_3000.npz")
    np.testing.assert_array_equal(snap["table/scale"][0], w)
    kept = res.graphs[2_000][0]
    np.testing.assert_array_equal(kept["scale"], w)
    assert kept["nodes"][:, :2].max() <= 1.0 + 1e-5
    import jax.numpy as jnp

    from imrl_jax.learn import options as opt
    table = opt.SkillTable(**{f: jnp.asarray(snap[f"table/{f}"][0]) for f in
                              ("nodes", "node_cluster", "node_valid", "option_src", "option_dst", "option_valid",
                               "scale")})
    nodes, valid, cl = (np.asarray(snap[f"table/{f}"][0]) for f in ("nodes", "node_valid", "node_cluster"))
    rng = np.random.default_rng(0)
    for s in rng.random((50, 4)).astype(np.float32):
        d2 = np.where(valid, ((nodes - s * w) ** 2).sum(1), np.inf)
        assert int(opt.nearest_cluster(table, jnp.asarray(s))) == int(cl[np.argmin(d2)])
    flat = dataclasses.replace(cfg, graph_scale="layout")
    np.testing.assert_allclose(flat.graph_scale_vector(), [pos, pos, vel, vel])
    assert dataclasses.replace(flat, graph_weights=(1.0, 1.0)).graph_scale_vector() is None
    with pytest.raises(ValueError, match="graph_scale must be one of valley, layout"):
        dataclasses.replace(cfg, graph_scale="grid")

"""The notebook surface (imrl_jax.analysis.interactive): load_results on folders the real writers made in tmp_path,
the plot functions' figures and what they draw, and the errors for bad folders and arguments."""

import json

import jax
import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch

from imrl_jax import files
from imrl_jax.agents.development import DevelopmentConfig
from imrl_jax.agents.development_results import WINDOW_METRICS, Results, save_results
from imrl_jax.agents.flat import FlatConfig
from imrl_jax.agents.octopus_config import OctopusDevelopmentConfig
from imrl_jax.agents.octopus_development import DOMAIN
from imrl_jax.agents.octopus_development import run_identity as octopus_identity
from imrl_jax.agents.protocol import PhaseConfig, TaskResults
from imrl_jax.agents.skill_agent import TaskConfig
from imrl_jax.analysis import (
    FigureFolder,
    OctopusResults,
    execute_skill,
    figures,
    load_results,
    plot_arm_sequence,
    plot_cluster_shapes,
    plot_explore,
    plot_graph,
    plot_skill_execution,
    plot_success,
    plot_tasks,
    random_rollout,
    snapshot_path,
    state_from_obs,
)
from imrl_jax.analysis.fig7 import smooth, synthetic_snapshot
from imrl_jax.envs.octopus import OctopusArm

SEEDS = [3, 5]


def _graph_record(rng, n=30):
    """Two blobs of nodes (valleys 0 and 1, clusters 0 and 1) joined by one edge, a ring of edges in each."""
    nodes = np.concatenate([rng.normal(0.25, 0.03, (n // 2, 4)), rng.normal(0.75, 0.03, (n - n // 2, 4))])
    labels = np.repeat([0, 1], [n // 2, n - n // 2]).astype(np.int32)
    src = np.arange(n)
    dst = np.where(labels == 0, (src + 1) % (n // 2), n // 2 + (src - n // 2 + 1) % (n - n // 2))
    edges = np.concatenate([np.stack([src, dst]), [[0], [n // 2]]], axis=1).astype(np.int32)
    return {"nodes": nodes.astype(np.float32), "edges": edges, "edge_counts": np.ones(edges.shape[1], np.float32),
            "labels": labels, "valley": labels.copy()}


def _development(rng) -> Results:
    """A 10 000-step development `Results` of two seeds with made-up numbers of the right shapes."""
    cfg = DevelopmentConfig(total_steps=10_000, snapshot_steps=(), graph_steps=(10_000,))
    w, c, o = 10, 2, cfg.capacity_options
    metrics = {k: rng.uniform(0, 1, (2, w)) for k in WINDOW_METRICS}
    metrics["n_successes"] = rng.integers(0, 5, (2, w)).astype(float)
    metrics["n_failures"] = rng.integers(0, 5, (2, w)).astype(float)
    metrics["n_choices"] = rng.integers(1, 20, (2, w)).astype(float)
    metrics.update({k: rng.integers(0, 5, (2, c)).astype(float) for k in ("n_nodes", "n_clusters", "n_skills",
                                                                            "n_installed")})
    per_skill = {k: rng.integers(0, 3, (2, w, o)).astype(float) for k in ("successes", "failures", "choices")}
    return Results(config=cfg, seeds=SEEDS, steps=np.arange(1, w + 1) * 1_000, chunk_steps=np.arange(1, c + 1) * 5_000,
                   metrics=metrics, per_skill=per_skill, graphs={10_000: [_graph_record(rng), _graph_record(rng)]},
                   final_skills=[[(0, 1), (1, 0)], [(0, 1)]], timings={"total_s": 1.0})


def _tasks(rng, config, n_episodes=12) -> TaskResults:
    x = rng.uniform(50, 10_000, (2, n_episodes))
    return TaskResults(config=config, seeds=SEEDS, steps_per_episode=x, tasks=rng.integers(0, 12, x.shape).astype(
        np.int32), solved=x < 10_000, total_steps=int(x.sum(1).max()), timings={"total_s": 1.0}, label="t")


@pytest.fixture
def dev_folder(tmp_path):
    res = _development(np.random.default_rng(0))
    save_results(res, tmp_path / "dev")
    return res, tmp_path / "dev"


def test_a_development_folder_loads_as_results(dev_folder):
    res, folder = dev_folder
    got = load_results(folder)
    assert isinstance(got, Results) and got.seeds == SEEDS and got.folder == folder
    for k, v in res.metrics.items():
        np.testing.assert_array_equal(got.metrics[k], v)
    assert got.final_skills == res.final_skills
    np.testing.assert_array_equal(got.graphs[10_000][1]["labels"], res.graphs[10_000][1]["labels"])


def test_the_main_jobs_folder_loads_its_run(tmp_path):
    res = _development(np.random.default_rng(1))
    save_results(res, tmp_path / "main" / "run")
    (tmp_path / "main" / "graphs.png").write_bytes(b"")  # the job's pictures beside the run
    got = load_results(tmp_path / "main")
    assert isinstance(got, Results) and got.folder == tmp_path / "main" / "run"
    np.testing.assert_array_equal(got.metrics["n_skills"], res.metrics["n_skills"])


def test_a_figure7_folder_loads_one_task_results_per_setting(tmp_path):
    rng = np.random.default_rng(2)
    skills = _tasks(rng, TaskConfig(protocol=PhaseConfig(n_episodes=12)))
    flat = _tasks(rng, FlatConfig(protocol=PhaseConfig(n_episodes=12)))
    skills.save(tmp_path / "fig7" / "novelty_10000", skills="digest")
    flat.save(tmp_path / "fig7" / "flat")
    files.claim(tmp_path / "fig7" / "unfinished", files.RunIdentity("tasks", {"a": 1}, SEEDS))
    files.write_json(tmp_path / "fig7" / "summary.json", {"flat": {}})
    with pytest.warns(UserWarning, match="unfinished"):
        got = load_results(tmp_path / "fig7")
    assert sorted(got) == ["flat", "novelty_10000"]
    assert all(isinstance(r, TaskResults) for r in got.values())
    np.testing.assert_array_equal(got["flat"].steps_per_episode, flat.steps_per_episode)
    np.testing.assert_array_equal(got["novelty_10000"].solved, skills.solved)

    fig = plot_tasks(got, smooth=4)  # "flat" is taken as the flat agent
    ax = fig.axes[0]
    labels = [line.get_label() for line in ax.get_lines()]
    assert labels == ["novelty_10000", "No skills"] and ax.get_yscale() == "log"
    want = np.nanmean(smooth(flat.steps_per_episode, 4), axis=0)
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), want)
    np.testing.assert_array_equal(ax.get_lines()[1].get_xdata(), np.arange(4, 13))  # each window's last episode


def test_a_task_setting_folder_loads_as_task_results(tmp_path):
    r = _tasks(np.random.default_rng(3), FlatConfig(protocol=PhaseConfig(n_episodes=12)))
    r.save(tmp_path / "flat")
    got = load_results(tmp_path / "flat")
    assert isinstance(got, TaskResults) and got.seeds == SEEDS
    fig = plot_tasks(got, smooth=1, optimum=300.0)
    np.testing.assert_allclose(fig.axes[0].get_lines()[0].get_ydata(), r.steps_per_episode.mean(0))
    assert fig.axes[0].get_lines()[-1].get_ydata()[0] == 300.0


def test_a_figure_or_study_folder_gives_its_documents_arrays_and_pictures(tmp_path):
    files.write_json(tmp_path / "summary.json", {"novelty": {"at_1e5": 0.66}})
    (tmp_path / "fig5_success.png").write_bytes(b"\x89PNG")
    got = load_results(tmp_path)
    assert isinstance(got, FigureFolder) and got.summary["novelty"]["at_1e5"] == 0.66
    assert [p.name for p in got.images] == ["fig5_success.png"] and got.arrays == {}
    files.write_json(tmp_path / "study" / "discovery.json", {"seeds": [0]})
    files.write_npz(tmp_path / "study" / "discovery.npz", {"skills": np.arange(3)})
    got = load_results(tmp_path / "study")
    assert got.summary is None and got.documents == {"discovery": {"seeds": [0]}}
    np.testing.assert_array_equal(got.arrays["discovery"]["skills"], np.arange(3))


def test_plot_graph_draws_both_colourings_and_one_arrow_per_skill(dev_folder):
    res, _ = dev_folder
    fig = plot_graph(res, seed=3)
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    arrows = [p for p in fig.axes[1].patches if isinstance(p, FancyArrowPatch)]
    assert len(arrows) == len(res.final_skills[0]) == 2
    assert "2 skills" in fig.axes[1].get_title() and "30 nodes" in fig.axes[0].get_title()
    assert len([p for p in plot_graph(res, seed=5).axes[1].patches if isinstance(p, FancyArrowPatch)]) == 1
    assert not [p for p in plot_graph(res, seed=3, skills=False).axes[1].patches if isinstance(p, FancyArrowPatch)]
    with pytest.raises(ValueError, match=r"seeds are \[3, 5\]"):
        plot_graph(res, seed=0)
    with pytest.raises(ValueError, match=r"kept: \[10000\]"):
        plot_graph(res, step=5_000, seed=3)
    res.graphs[10_000] = res.graphs[10_000][:1]  # seed 5 had fewer than 2 nodes at that discovery
    with pytest.raises(ValueError, match="seed 5 kept no graph at step 10000"):
        plot_graph(res, seed=5)


def test_plot_success_and_explore_draw_the_binned_means(dev_folder):
    res, _ = dev_folder
    fig = plot_success(res)
    x, ratio = figures.binned_success_ratio(res)
    line = fig.axes[0].get_lines()[0]
    np.testing.assert_array_equal(line.get_xdata(), x)
    np.testing.assert_allclose(line.get_ydata(), np.nanmean(ratio, axis=0))
    assert fig.axes[0].get_ylim() == (0.0, 1.0)
    fig = plot_explore({"a": res, "b": res}, bin_steps=2_000)
    x, share = figures.binned_explore_share(res, 2_000)
    assert len(fig.axes) == 2
    np.testing.assert_allclose(fig.axes[1].get_lines()[0].get_ydata(), np.nanmean(share, axis=0))
    np.testing.assert_allclose(fig.axes[1].get_lines()[1].get_ydata(), 1 - np.nanmean(share, axis=0))
    with pytest.raises(ValueError, match="no results"):
        plot_success({})


def test_the_scripts_figure_functions_still_write_their_pngs(dev_folder, tmp_path):
    res, _ = dev_folder
    figures.plot_success({"novelty": res}, tmp_path / "s.png")
    figures.plot_explore({"novelty": res}, tmp_path / "e.png")
    figures.plot_agent_graphs(res, tmp_path / "g.png")
    assert all((tmp_path / f).stat().st_size > 1_000 for f in ("s.png", "e.png", "g.png"))


def test_snapshot_path_names_the_steps_there_are(dev_folder):
    res, folder = dev_folder
    res.folder = folder  # as run_development(out=folder) returns it
    with pytest.raises(ValueError, match="no snapshot_"):
        snapshot_path(res)
    (folder / "snapshot_10000.npz").write_bytes(b"")
    assert snapshot_path(res) == folder / "snapshot_10000.npz"
    with pytest.raises(ValueError, match=r"there are \[10000\]"):
        snapshot_path(res, 5_000)
    res.folder = None
    with pytest.raises(ValueError, match="no folder"):
        snapshot_path(res)


# ------------------------------------------------------------------------------------------ bad folders
def test_a_missing_or_foreign_folder_is_refused_by_name(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_results(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(files.FileFormatError, match="empty: not a results folder"):
        load_results(tmp_path / "empty")
    (tmp_path / "foreign").mkdir()
    files.write_json(tmp_path / "foreign" / "config.json", {"learning_rate": 3})
    files.write_npz(tmp_path / "foreign" / "metrics.npz", {"x": np.zeros(3)})
    with pytest.raises(files.FileFormatError, match="foreign/config.json: neither a development nor a task"):
        load_results(tmp_path / "foreign")


def test_damaged_files_are_refused_naming_the_file(dev_folder, tmp_path):
    _, folder = dev_folder
    (folder / "metrics.npz").write_bytes(b"not a zip file")
    with pytest.raises(files.FileFormatError, match="metrics.npz"):
        load_results(folder)
    (folder / "run.json").write_text("{broken")
    with pytest.raises(files.FileFormatError, match="run.json"):
        load_results(folder)


def test_a_pickled_array_is_never_loaded(tmp_path):
    res = _development(np.random.default_rng(4))
    save_results(res, tmp_path / "dev")
    np.savez(tmp_path / "dev" / "metrics.npz", steps=np.array([object()], dtype=object))
    with pytest.raises(files.FileFormatError, match="metrics.npz"):
        load_results(tmp_path / "dev")


def test_unknown_kinds_and_unfinished_runs_are_refused(tmp_path):
    files.claim(tmp_path / "sweep", files.RunIdentity("something_else", {"a": 1}, [0]))
    files.write_npz(tmp_path / "sweep" / "metrics.npz", {"x": np.zeros(1)})
    with pytest.raises(files.FileFormatError, match="kind 'something_else'"):
        load_results(tmp_path / "sweep")
    files.claim(tmp_path / "running", files.RunIdentity("development", {"a": 1}, [0]))
    with pytest.raises(files.FileFormatError, match="running: the development run there is not finished"):
        load_results(tmp_path / "running")


def test_a_development_folder_of_another_run_is_refused(dev_folder):
    _, folder = dev_folder
    doc = json.loads((folder / "run.json").read_text())
    doc["seeds"] = [0, 1]
    (folder / "run.json").write_text(json.dumps(doc))
    with pytest.raises(files.FileFormatError, match="does not belong to"):
        load_results(folder)


# ------------------------------------------------------------------------------------------------ octopus
@pytest.fixture(scope="module")
def octopus_folder(tmp_path_factory):
    """An octopus development folder in the layout `run_octopus_development` writes (run.json, summary.json,
    metrics.npz, a snapshot through `files.save_snapshot`): one seed, two clusters of arm states from a random
    rollout (the rest state's and a later one), a skill each way with random policy weights."""
    folder = tmp_path_factory.mktemp("octopus") / "run"
    cfg = OctopusDevelopmentConfig(total_steps=10_000, snapshot_steps=(10_000,))
    files.claim(folder, octopus_identity(cfg, [0]))
    key = files.identity_key(files.read_identity(folder))
    env = OctopusArm()
    states = random_rollout(40, seed=1)
    obs = np.asarray(jax.vmap(env.get_obs)(states), np.float32)  # (41, 98) raw units
    n, o = 32, cfg.capacity_options
    nodes = np.zeros((n, 98), np.float32)
    nodes[:8], nodes[8:16] = obs[:8], obs[-8:]
    cluster = np.full(n, -1, np.int32)
    cluster[:8], cluster[8:16] = 0, 1
    src, dst, valid = np.full(o, -1, np.int32), np.full(o, -1, np.int32), np.zeros(o, bool)
    valid[:3], src[1:3], dst[1:3] = True, [0, 1], [1, 0]
    arrays = {"option_w": np.random.default_rng(0).normal(0, 1, (1, o, 297)).astype(np.float32),
              "option_offsets": np.zeros((1, o, 0), np.float32), "table/nodes": nodes[None],
              "table/node_cluster": cluster[None], "table/node_valid": (cluster >= 0)[None],
              "table/option_src": src[None], "table/option_dst": dst[None], "table/option_valid": valid[None],
              "domain": np.asarray(DOMAIN), "n_seeds": np.asarray(1)}
    files.save_snapshot(folder / "snapshot_10000.npz", arrays, 10_000, key)
    summary = {"config": cfg.to_dict(), "seeds": [0], "per_seed": [{"seed": 0, "skills": [[0, 1], [1, 0]]}]}
    files.write_json(folder / "summary.json", summary)
    files.write_npz(folder / "metrics.npz", {"chunk/n_nodes": np.array([[10, 16]]), "chunk/n_skills": np.array(
        [[0, 2]]), "sum/steps": np.ones((1, o)), files.RUN_KEY: np.asarray(key)})
    return folder, obs


def test_an_octopus_folder_loads_with_its_snapshots(octopus_folder):
    folder, _ = octopus_folder
    got = load_results(folder)
    assert isinstance(got, OctopusResults) and got.seeds == [0] and got.config.total_steps == 10_000
    assert got.snapshots == {10_000: folder / "snapshot_10000.npz"}
    np.testing.assert_array_equal(got.chunks["n_skills"], [[0, 2]])
    assert got.summary["per_seed"][0]["skills"] == [[0, 1], [1, 0]]


def test_octopus_pictures_clusters_and_a_skill_from_rest(octopus_folder):
    folder, obs = octopus_folder
    run = load_results(folder)
    fig = plot_cluster_shapes(run)
    shown = [ax for ax in fig.axes if ax.axison]
    assert len(shown) == 2 and [ax.get_title() for ax in shown] == ["cluster 0: 8 nodes, skills to [1]",
                                                                      "cluster 1: 8 nodes, skills to [0]"]
    states, info = execute_skill(run)  # slot 1 starts in cluster 0, the rest state's
    assert info["option"] == 1 and (info["source"], info["target"]) == (0, 1)
    assert 1 <= info["steps"] <= 10 and info["outcome"] in ("success", "failure", "interrupted")
    assert states.pos.shape == (info["steps"] + 1, 2, 12, 2) and len(info["clusters"]) == info["steps"]
    np.testing.assert_allclose(np.asarray(states.pos[0]), np.asarray(random_rollout(1).pos[0]))  # from rest
    _, other = execute_skill(run, option=2)  # from cluster 1's medoid, not from rest
    assert (other["source"], other["target"]) == (1, 0)
    fig = plot_skill_execution(run, option=1)
    assert f"skill 1 (cluster 0 → 1), {info['steps']} steps, {info['outcome']}" in fig.axes[0].get_title()
    with pytest.raises(ValueError, match="no skill in slot 5"):
        execute_skill(run, option=5)
    with pytest.raises(ValueError, match=r"seeds are \[0\]"):
        plot_cluster_shapes(run, seed=2)


def test_arm_sequences_fade_from_the_first_colour_to_the_last(octopus_folder):
    _, obs = octopus_folder
    states = random_rollout(12, seed=1, hold=4)
    assert states.pos.shape == (13, 2, 12, 2)
    fig = plot_arm_sequence(states, colours=("#ffff00", "#ff0000"), every=6)
    faces = [p.get_facecolor()[:3] for p in fig.axes[0].patches]
    assert len(faces) == 3 * 12  # states 0, 6 and 12, 12 compartments each
    np.testing.assert_allclose(faces[0], (1, 1, 0))
    np.testing.assert_allclose(faces[-1], (1, 0, 0))
    st = state_from_obs(obs[5])  # a graph node (a raw observation) back to the arm it shows
    np.testing.assert_allclose(np.asarray(OctopusArm().get_obs(st)), obs[5], atol=1e-6)
    with pytest.raises(ValueError, match="2 \\+ 8·N"):
        state_from_obs(np.zeros(97))
    with pytest.raises(ValueError, match="n_steps and hold"):
        random_rollout(0)
    with pytest.raises(ValueError, match="no states"):
        plot_arm_sequence([])


def test_a_multivalley_snapshot_is_no_octopus_snapshot(tmp_path):
    files.save_snapshot(tmp_path / "snapshot_1.npz", synthetic_snapshot(n_nodes=20), 1)
    with pytest.raises(files.FileFormatError, match="not an octopus development snapshot"):
        plot_cluster_shapes(tmp_path / "snapshot_1.npz")

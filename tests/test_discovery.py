"""Discovery assessment (imrl_jax.analysis.discovery) and the discovery_check study's files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from imrl_jax.analysis.discovery import adjacent_pairs, assess, node_valleys, summarise
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import scale

ROOT = Path(__file__).resolve().parents[1]


def brute_adjacent(n):
    """Ordered pairs of grid cells one step apart, by coordinates (independent of the index arithmetic)."""
    cells = {(i, j): i + n * j for i in range(n) for j in range(n)}
    return {(cells[a], cells[b]) for a in cells for b in cells if abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1}


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_adjacent_pairs_match_grid(n):
    assert adjacent_pairs(n) == brute_adjacent(n)
    assert len(adjacent_pairs(n)) == 4 * n * (n - 1)


def test_adjacent_pairs_restricted_to_visited():
    assert adjacent_pairs(2, [0, 1, 3]) == {(0, 1), (1, 0), (1, 3), (3, 1)}
    assert adjacent_pairs(3, [0, 4]) == set()


def test_node_valleys_agree_with_env():
    env = MultiValley(3)
    rng = np.random.default_rng(0)
    low, high = env.bounds
    raw = rng.uniform(low, high, size=(200, 4)).astype(np.float32)
    got = node_valleys(env, np.asarray(scale(raw, env.bounds)))
    want = np.asarray(env.valley_index(raw[:, :2]))
    assert (got == want).mean() > 0.99  # float32 round trip may move a point on a ridge


def _perfect(n_per=50):
    valleys = np.repeat(np.arange(4), n_per)
    labels = valleys + 10  # identities need not be the valley numbers
    skills = [(a + 10, b + 10) for a, b in sorted(adjacent_pairs(2))]
    return labels, valleys, skills


def test_assess_exact_skill_set():
    labels, valleys, skills = _perfect()
    d = assess(labels, np.arange(10, 14), skills, valleys, 2)
    assert d["exact"] and d["clusters_ok"]
    assert d["n_skills"] == 8 and d["nonadjacent_skills"] == [] and d["missing_skills"] == []
    assert all(c["purity"] == 1.0 for c in d["clusters"].values())
    json.dumps(d)  # JSON-ready


def test_assess_flags_diagonal_missing_split_and_impurity():
    labels, valleys, skills = _perfect()
    d = assess(labels, np.arange(10, 14), skills + [(10, 13)], valleys, 2)
    assert not d["exact"] and d["nonadjacent_skills"] == [[0, 3]]
    d = assess(labels, np.arange(10, 14), skills[:-2], valleys, 2)
    assert not d["exact"] and len(d["missing_skills"]) == 2 and d["clusters_ok"]
    split = labels.copy()
    split[:25] = 20  # valley 0 in two established clusters
    d = assess(split, np.asarray([10, 11, 12, 13, 20]), skills, valleys, 2)
    assert not d["clusters_ok"] and not d["exact"]
    impure = labels.copy()
    impure[:8] = 11  # 8 of valley 0's nodes in valley 1's cluster: purity 50 / 58
    d = assess(impure, np.arange(10, 14), skills, valleys, 2, min_purity=0.9)
    assert abs(d["clusters"]["11"]["purity"] - 50 / 58) < 1e-12 and not d["clusters_ok"]
    assert assess(impure, np.arange(10, 14), skills, valleys, 2, min_purity=0.85)["exact"]


def test_assess_counts_only_visited_valleys():
    labels, valleys, skills = _perfect()
    keep = valleys < 2
    d = assess(labels[keep], np.asarray([10, 11]), [(10, 11), (11, 10)], valleys[keep], 2)
    assert d["visited"] == [0, 1] and d["exact"]
    # the share against every valley of the layout counts only seeds that found all four
    full = assess(labels, np.arange(10, 14), skills, valleys, 2)
    summary = summarise([d, full])
    assert summary["exact_share"] == 1.0 and summary["exact_all_share"] == 0.5


def test_assess_and_summarise_reject_bad_input():
    with pytest.raises(ValueError, match="one entry per node"):
        assess(np.zeros(3, int), [0], [], np.zeros(4, int), 2)
    with pytest.raises(ValueError, match="no seeds"):
        summarise([])


def test_discovery_check_random_writes_plain_files(tmp_path):
    out = tmp_path / "dc"
    cmd = [sys.executable, str(ROOT / "experiments/studies/discovery_check.py"), "--seeds", "0,1", "--steps",
           "10000", "--at", "5000", "--source", "random", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "discovery.json").read_text())
    assert set(rep["steps"]) == {"5000", "10000"}
    env = MultiValley(2)
    low, high = env.bounds
    with np.load(out / "discovery.npz", allow_pickle=False) as z:
        assert list(z["seeds"]) == [0, 1]
        for k, d in enumerate(rep["steps"]["10000"]["per_seed"]):
            nodes = z[f"nodes/{k}"]
            assert nodes.shape == (d["n_nodes"], 4)
            assert np.all(nodes >= low - 1e-5) and np.all(nodes <= high + 1e-5)  # raw units, not [0, 1]
            assert nodes[:, :2].min() < 0.0  # raw x, y start at -pi/2: a scaled file would be >= 0
            labels = z[f"labels/{k}"]
            assert labels.shape == (d["n_nodes"],)
            skills = z[f"skills/{k}"]
            assert skills.ndim == 2 and skills.shape[1] == 2
            # the summary recomputed from the file's arrays
            again = assess(labels, z[f"established/{k}"], [tuple(s) for s in skills],
                           np.asarray(env.valley_index(nodes[:, :2])), 2, visited=z[f"visited/{k}"].tolist())
            assert again["exact"] == d["exact"] and again["n_skills"] == d["n_skills"]
            assert 0 in z[f"visited/{k}"].tolist()  # the walk starts in valley 0


@pytest.mark.parametrize("args, message", [
    (["--at", "1234"], "multiples"),
    (["--seeds", "3,3"], "distinct"),
    (["--min-purity", "0"], "min-purity"),
    (["--set", "ogahc.bogus=1"], "bogus"),
])
def test_discovery_check_refuses_bad_arguments(tmp_path, args, message):
    cmd = [sys.executable, str(ROOT / "experiments/studies/discovery_check.py"), "--steps", "10000", "--source",
           "random", "--out", str(tmp_path / "x"), *args]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode != 0 and message in r.stderr
    assert not (tmp_path / "x" / "discovery.json").exists()


def test_assess_names_the_first_cause():
    labels, valleys, skills = _perfect()
    est = np.arange(10, 14)
    assert assess(labels, est, skills, valleys, 2, min_cluster_size=40)["cause"] == "exact"
    assert assess(labels, est, skills[:-2], valleys, 2, min_cluster_size=40)["cause"] == "skills"
    assert assess(labels, est, skills[:-2], valleys, 2, min_cluster_size=60)["cause"] == "unexplored"
    split = labels.copy()
    split[:25] = 20
    assert assess(split, np.asarray([10, 11, 12, 13, 20]), skills, valleys, 2)["cause"] == "split"
    merged = labels.copy()
    merged[valleys == 3] = 12  # valleys 2 and 3 in one cluster
    d = assess(merged, np.arange(10, 13), skills, valleys, 2, min_cluster_size=40)
    assert d["cause"] == "mixed" and d["nodes_per_valley"] == [50, 50, 50, 50]
    assert summarise([d, assess(labels, est, skills, valleys, 2)])["causes"]["mixed"] == 1


def test_discovery_check_replay_reclusters_kept_graphs(tmp_path):
    """Two valleys of 45 nodes (cliques) joined by three edges, kept at two discovery calls: the replay finds the two
    valleys as two clusters and the two skills between them."""
    from imrl_jax import files

    rng = np.random.default_rng(0)
    n = 45
    nodes = np.concatenate([np.column_stack([0.25 + 0.05 * rng.random(n), 0.25 + 0.05 * rng.random(n),
                                             0.5 + 0.1 * rng.random((n, 2))]),
                            np.column_stack([0.75 + 0.05 * rng.random(n), 0.25 + 0.05 * rng.random(n),
                                             0.5 + 0.1 * rng.random((n, 2))])]).astype(np.float32)
    src, dst = [], []
    for block in (range(n), range(n, 2 * n)):
        for a in block:
            for b in block:
                if a != b:
                    src.append(a)
                    dst.append(b)
    for t in range(3):
        src += [t, n + t]
        dst += [n + t, t]
    run = tmp_path / "run"
    run.mkdir()
    arrays = {}
    for step in (5000, 10000):
        arrays[f"graph/{step}/0/nodes"] = nodes
        arrays[f"graph/{step}/0/edges"] = np.array([src, dst], np.int32)
        arrays[f"graph/{step}/0/edge_counts"] = np.ones(len(src), np.float32)
    files.write_npz(run / files.METRICS_FILE, arrays)
    files.write_json(run / files.CONFIG_FILE, {"seeds": [7]})
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "experiments/studies/discovery_check.py"), "--replay", str(run), "--steps",
           "10000", "--at", "5000", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((out / "discovery.json").read_text())
    d = rep["steps"]["10000"]["per_seed"][0]
    assert d["seed"] == 7 and d["visited"] == [0, 1] and d["n_established"] == 2
    assert d["skills"] == [[0, 1], [1, 0]] and d["exact"]
    assert rep["source"].startswith("replay")

"""The skills-alone reference study: its task pairs cover the 12 tasks once, unfinished episodes count as the cap,
and Figure 7 refuses a file that is not such a reference."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from imrl_jax import files
from imrl_jax.envs.multivalley import MultiValley

ROOT = Path(__file__).resolve().parents[1]


def _load(rel):
    spec = importlib.util.spec_from_file_location(Path(rel).stem, ROOT / rel)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


SR = _load("experiments/studies/skills_reference.py")
F7 = _load("experiments/paper/fig7_tasks.py")


def test_pairs_hold_every_task_once_each_with_its_reverse():
    tasks = np.asarray(MultiValley(2).tasks)
    pairs = SR.task_pairs(2)
    flat = [t for p in pairs for t in p]
    assert sorted(flat) == list(range(len(tasks)))
    for i, j in pairs:
        assert tuple(tasks[i]) == tuple(tasks[j][::-1])


def test_last_block_counts_an_unfinished_episode_as_the_cap():
    class R:
        steps_per_episode = np.array([[1.0, 2.0, np.nan, 4.0], [5.0, 6.0, 7.0, 8.0]])

    got = SR.last_block(R, 2, 100)
    assert got.tolist() == [(100 + 4) / 2, (7 + 8) / 2]


def test_fig7_reads_a_reference_and_refuses_a_foreign_file(tmp_path):
    good = tmp_path / "reference.json"
    files.write_json(good, {"snapshot": "results/development/run/snapshot_150000.npz", "pairs": [[0, 3]],
                            "episodes": 10, "last": 5, "skills": {"estimate": 321.0, "ci95": [300.0, 340.0]}})
    ref = F7.skills_references([good], quiet=True)
    assert ref == {"run/snapshot_150000": {"estimate": 321.0, "ci95": [300.0, 340.0], "pairs": [[0, 3]],
                                           "episodes": 10, "last": 5, "file": str(good)}}
    bad = tmp_path / "other.json"
    files.write_json(bad, {"something": 1})
    with pytest.raises(SystemExit, match="not a reference.json"):
        F7.skills_references([bad], quiet=True)


def test_fig7_compares_motivations_pairwise_at_each_length():
    rng = np.random.default_rng(0)

    class R:
        def __init__(self, shift):
            self.steps_per_episode = 1000.0 + shift + rng.normal(0, 1, (6, 40))

    results = {"flat": R(0), "novelty_50000": R(0), "prediction_error_50000": R(-500),
               "competence_progress_50000": R(300), "novelty_150000": R(0)}
    pairs = F7.motivation_pairs(results, ["novelty", "prediction_error", "competence_progress"], [(0, 40)])
    assert set(pairs) == {"prediction_error - novelty @ 50000", "competence_progress - novelty @ 50000",
                          "competence_progress - prediction_error @ 50000"}  # 150k: only novelty ran
    w = pairs["competence_progress - prediction_error @ 50000"]["0-40"]
    direct = (results["competence_progress_50000"].steps_per_episode.mean()
              - results["prediction_error_50000"].steps_per_episode.mean())
    assert w["diff"] == pytest.approx(direct) and w["separated"] and w["diff_ci95"][0] > 0

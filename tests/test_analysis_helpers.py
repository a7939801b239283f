"""imrl_jax.analysis.fig7 and imrl_jax.analysis.exploration: the helpers the experiment scripts share."""

import math

import jax
import numpy as np
import pytest

from imrl_jax.analysis.exploration import node_valleys, random_exploration
from imrl_jax.analysis.fig7 import WINDOWS, episode_windows, smooth, synthetic_snapshot
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import scale, unscale


def _smooth_reference(x: np.ndarray, width: int) -> np.ndarray:
    """Plain loops: entry i of a row is the mean of the finite values of that row's x[i : i + width], NaN if none."""
    rows = x.reshape(-1, x.shape[-1])
    out = np.full((rows.shape[0], x.shape[-1] - width + 1), np.nan)
    for r, row in enumerate(rows):
        for i in range(out.shape[1]):
            window = [v for v in row[i : i + width] if math.isfinite(v)]
            if window:
                out[r, i] = sum(window) / len(window)
    return out.reshape(x.shape[:-1] + (out.shape[1],))


@pytest.mark.parametrize("width", [2, 5, 17])
def test_smooth_is_the_nan_aware_moving_average_of_the_valid_part(width):
    rng = np.random.default_rng(width)
    x = rng.uniform(100, 10_000, (3, 2, 40))
    x[rng.random(x.shape) < 0.3] = np.nan  # unfinished episodes
    x[0, 1, 5:30] = np.nan  # a run of them longer than every window here
    x[1, 0] = np.nan  # a row without any finished episode
    got = smooth(x, width)
    want = _smooth_reference(x, width)
    assert got.shape == (3, 2, 40 - width + 1)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)
    assert np.isnan(got[1, 0]).all()


def test_smooth_leaves_short_or_unit_width_input_as_it_is():
    x = np.arange(10.0)[None]
    assert smooth(x, 1) is x
    assert smooth(x, 0) is x
    assert smooth(x, 11) is x
    np.testing.assert_allclose(smooth(x, 10), [[4.5]])


def test_episode_windows_clip_to_the_run_and_end_with_its_last_500_episodes():
    assert episode_windows(5_000) == [*WINDOWS, (4_500, 5_000)]
    assert episode_windows(2_000) == [*WINDOWS[:-1], (1_500, 2_000)]  # (4000, 5000) starts after the end
    # 1 000 episodes: (1000, 2000) starts at the end and is dropped; the last 500 are (500, 1000) again
    assert episode_windows(1_000) == [(0, 100), (0, 500), (0, 1_000), (500, 1_000)]
    assert episode_windows(30) == [(0, 30)]  # the --quick run: every window clips to the whole run
    assert episode_windows(700) == [(0, 100), (0, 500), (0, 700), (500, 700), (200, 700)]


def test_synthetic_snapshot_has_one_skill_per_ordered_pair_of_adjacent_valleys():
    snap = synthetic_snapshot(n_nodes=64, seed=3)
    assert all(v.shape[0] == 1 for v in snap.values())
    nodes = snap["table/nodes"][0]
    assert nodes.shape == (64, 4) and nodes.dtype == np.float32
    assert ((nodes >= 0) & (nodes <= 1)).all()
    env = MultiValley(2)
    want = np.asarray(env.valley_index(np.asarray(unscale(nodes, env.bounds))[:, :2]))
    np.testing.assert_array_equal(snap["table/node_cluster"][0], want)
    assert snap["table/node_valid"][0].all()
    ok, src, dst = (snap[f"table/option_{f}"][0] for f in ("valid", "src", "dst"))
    assert ok.shape == (32,) and ok[0] and ok.sum() == 9  # the exploration slot and 8 skills
    pairs = {(int(a), int(b)) for a, b in zip(src[1:9], dst[1:9], strict=True)}
    adjacent = {(a, b) for a in range(4) for b in range(4) if abs(a % 2 - b % 2) + abs(a // 2 - b // 2) == 1}
    assert pairs == adjacent
    assert (src[9:] == -1).all() and (dst[9:] == -1).all() and not ok[9:].any()
    assert snap["option_w"].shape[:4] == (1, 32, 4, 10)
    np.testing.assert_allclose(snap["option_w"].sum(axis=3), -100.0, rtol=1e-6)  # every value -100 over 10 tilings
    again = synthetic_snapshot(n_nodes=64, seed=3)
    assert all(np.array_equal(again[k], v) for k, v in snap.items())


def test_random_exploration_is_one_continuing_run_of_the_drawn_actions_from_valley_0():
    n = 60
    s, a, sn, env = random_exploration(n, seed=4)
    assert s.shape == sn.shape == (n, 4) and s.dtype == sn.dtype == np.float32
    assert a.shape == (n,) and a.dtype == np.int32 and ((a >= 0) & (a < env.n_actions)).all()
    np.testing.assert_array_equal(s[1:], sn[:-1])  # no resets
    np.testing.assert_allclose(np.asarray(unscale(s[0], env.bounds))[:2], env.valley_centre(0), atol=1e-6)
    np.testing.assert_allclose(np.asarray(unscale(s[0], env.bounds))[2:], 0.0, atol=1e-6)
    # the same actions stepped one by one give the same states
    params = env.default_params
    _, state = env.reset(jax.random.PRNGKey(0), params)
    for t in range(n):
        obs, state, *_ = env.step(None, state, int(a[t]), params)
        np.testing.assert_allclose(np.asarray(scale(obs, env.bounds)), sn[t], atol=1e-6)
    s2, a2, sn2, _ = random_exploration(n, seed=4)
    assert np.array_equal(s, s2) and np.array_equal(a, a2) and np.array_equal(sn, sn2)
    assert not np.array_equal(a, random_exploration(n, seed=5)[1])


def test_node_valleys_labels_nodes_by_the_valley_of_their_position():
    env = MultiValley(2)
    centres = np.asarray([env.valley_centre(v) for v in range(4)])
    raw = np.concatenate([centres, np.zeros((4, 2), np.float32)], axis=1)
    nodes = np.asarray(scale(raw, env.bounds), np.float32)
    np.testing.assert_array_equal(node_valleys(env, nodes), [0, 1, 2, 3])

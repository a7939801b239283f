"""Figure 7's analysis helpers: the paper's statements, the episode windows compared with the flat agent and the
statistics of that comparison, the moving average of the learning curves, and the synthetic development snapshot
that benchmarks fall back on.

Used by experiments/paper/fig7_tasks.py and experiments/bench/bench_tasks.py; the task phase itself is
docs/tasks.md.
"""

from __future__ import annotations

import jax
import numpy as np

from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.learn import cmac

PAPER = {  # paper §4.1.3, Fig. 7, keyed by developmental steps (and "flat" for the agent without skills)
    10_000: "faster than flat at first, converges to considerably worse policies",
    30_000: "novelty: close to optimal; prediction error: not",
    50_000: "both approach the optimum considerably faster than flat, end slightly above the optimum (steps)",
    "flat": "reaches the optimum after about 5 000 episodes",
}
# Episode ranges [a, b) compared with flat: the paper's "at first" (0-100, 0-500, 0-1 000), the middle, and the end
# (4 000-5 000; the last 500 episodes are added by `episode_windows`).
WINDOWS = ((0, 100), (0, 500), (0, 1000), (500, 1000), (1000, 2000), (4000, 5000))


def episode_windows(n_episodes: int) -> list[tuple[int, int]]:
    """The episode ranges [a, b) of Figure 7's summary for a run of `n_episodes` episodes.

    `WINDOWS` clipped to the run (those starting at or after its end dropped), then its last 500 episodes;
    duplicates removed, first occurrence kept, in that order."""
    n = n_episodes
    return list(dict.fromkeys([(a, min(b, n)) for a, b in WINDOWS if a < n] + [(max(0, n - 500), n)]))


def window_stats(x: np.ndarray, flat: np.ndarray | None, a: int, b: int, n_resamples: int = 10_000,
                 seed: int = 0) -> dict:
    """Steps per episode over episodes [a, b) of one setting, x (seeds, episodes), against flat (seeds', episodes)
    or None: the mean over seeds of each seed's mean, its 95 % percentile-bootstrap interval, and against flat the
    difference of means (setting − flat; < 0: fewer steps than flat) with the 95 % bootstrap interval of the
    difference (seeds resampled within each group), whether that interval excludes 0, and Welch's t-test p-value
    (scipy.stats.ttest_ind, unequal variances). NaN episodes (unfinished) are left out of a seed's mean."""
    from scipy import stats

    from imrl_jax.analysis.results import bootstrap_ci

    def per_seed(y):
        with np.errstate(invalid="ignore"):
            v = np.nanmean(np.asarray(y, np.float64)[:, a:b], axis=1)
        return v[np.isfinite(v)]

    u = per_seed(x)
    out = {"mean": float(u.mean()) if u.size else float("nan"), "ci95": list(bootstrap_ci(u, n_resamples=n_resamples,
                                                                                           seed=seed))}
    if flat is None:
        return out
    f = per_seed(flat)
    rng = np.random.default_rng(seed)
    if u.size >= 2 and f.size >= 2:
        diffs = (u[rng.integers(0, u.size, (n_resamples, u.size))].mean(1)
                 - f[rng.integers(0, f.size, (n_resamples, f.size))].mean(1))
        lo, hi = (float(v) for v in np.percentile(diffs, [2.5, 97.5]))
        p = float(stats.ttest_ind(u, f, equal_var=False).pvalue)
    else:
        lo = hi = p = float("nan")
    out.update(diff=float(u.mean() - f.mean()) if u.size and f.size else float("nan"), diff_ci95=[lo, hi],
               separated=bool(hi < 0 or lo > 0), p_welch=p)
    return out


def smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Moving average over episodes (the last axis), the 'valid' part only; NaN-aware.

    x (..., E) e.g. steps per episode (seeds, episodes) -> (..., E - width + 1): entry i is the mean of the finite
    values among x[..., i : i + width], NaN where none is finite. Returns `x` itself (not a copy) when
    width <= 1 or E < width."""
    if width <= 1 or x.shape[-1] < width:
        return x
    ok = np.isfinite(x)
    c = np.cumsum(np.where(ok, x, 0.0), axis=-1)
    n = np.cumsum(ok, axis=-1)
    pad = np.zeros(x.shape[:-1] + (1,))
    c, n = np.concatenate([pad, c], -1), np.concatenate([pad, n], -1)
    s, k = c[..., width:] - c[..., :-width], n[..., width:] - n[..., :-width]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(k > 0, s / np.maximum(k, 1), np.nan)


def synthetic_snapshot(n_nodes: int = 400, seed: int = 0) -> dict:
    """A development snapshot for benchmarks when no real one is cached: one development seed on the 2 × 2
    multi-valley, `n_nodes` random nodes labelled by their valley, one fresh skill per ordered pair of adjacent
    valleys (8, option slots 1..8 of 32; slot 0 the exploration option).

    Returns the arrays of a snapshot file (`tasks.read_snapshot`'s layout), each with a leading axis of 1 (the
    seed): option_w (1, 32, 4 actions, 10 tilings, 2 304 tiles) float32 CMAC weights, every value -100
    (resolution (7, 7, 5, 5)); option_offsets (1, 32, 10, 4) float32; table/nodes (1, n_nodes, 4) float32 in
    scaled units; table/node_cluster (1, n_nodes) int32 (the valley); table/node_valid (1, n_nodes) bool, all True;
    table/option_src, table/option_dst (1, 32) int32 (-1 where unused); table/option_valid (1, 32) bool."""
    env = MultiValley(2)
    rng = np.random.default_rng(seed)
    nodes = rng.uniform(0, 1, (n_nodes, 4)).astype(np.float32)
    low, high = env.bounds
    valley = np.asarray(env.valley_index(low[:2] + nodes[:, :2] * (high[:2] - low[:2]))).astype(np.int32)
    pairs = [(0, 1), (1, 0), (0, 2), (2, 0), (1, 3), (3, 1), (2, 3), (3, 2)]
    o = 32
    src, dst, ov = np.full(o, -1, np.int32), np.full(o, -1, np.int32), np.zeros(o, bool)
    ov[0] = True
    for k, (a, b) in enumerate(pairs):
        src[k + 1], dst[k + 1], ov[k + 1] = a, b, True
    p = cmac.make(jax.random.PRNGKey(seed), (7, 7, 5, 5), 10, o)
    one = {"option_w": np.asarray(cmac.init_weights(p, 4, -100.0)), "option_offsets": np.asarray(p.offsets),
           "table/nodes": nodes, "table/node_cluster": valley, "table/node_valid": np.ones(n_nodes, bool),
           "table/option_src": src, "table/option_dst": dst, "table/option_valid": ov}
    return {k: v[None] for k, v in one.items()}

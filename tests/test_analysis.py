import math

import numpy as np
import pytest

from imrl_jax.analysis.results import mean_sem


def test_mean_sem_ignores_nan_against_a_plain_reference():
    x = np.array([[1.0, np.nan, 2.0], [3.0, np.nan, np.nan], [8.0, np.nan, 5.0]])
    mean, sem = mean_sem(x, axis=0)
    for j in range(3):
        vals = [v for v in x[:, j] if not math.isnan(v)]
        if not vals:
            assert math.isnan(mean[j]) and math.isnan(sem[j])
            continue
        m = sum(vals) / len(vals)
        assert math.isclose(mean[j], m)
        if len(vals) == 1:
            assert sem[j] == 0.0
        else:
            sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1))
            assert math.isclose(sem[j], sd / math.sqrt(len(vals)))


def test_success_summary_second_half_pools_each_seed_then_averages():
    """second_half = mean over seeds of (successes / endings) over the second half of the windows, with its SEM;
    at_1e5 averages the seed-mean ratios of the 5 000-step bins in (90k, 110k]."""
    from types import SimpleNamespace

    from imrl_jax.analysis import figures

    rng = np.random.default_rng(3)
    n_seeds, n_win = 4, 150  # 1 000-step windows, 150 000 steps
    ns = rng.integers(0, 5, (n_seeds, n_win))
    nf = rng.integers(0, 5, (n_seeds, n_win))
    res = SimpleNamespace(config=SimpleNamespace(window=1000), metrics={"n_successes": ns, "n_failures": nf})
    s = figures.success_summary(res)
    per_seed = [ns[i, 75:].sum() / (ns[i, 75:].sum() + nf[i, 75:].sum()) for i in range(n_seeds)]
    assert abs(s["second_half"] - np.mean(per_seed)) < 1e-12
    assert abs(s["second_half_sem"] - np.std(per_seed, ddof=1) / np.sqrt(n_seeds)) < 1e-12
    bins = []
    for b in (95, 100, 105, 110):  # bin ends in (90k, 110k]
        lo = b - 5
        r = [ns[i, lo:b].sum() / max(ns[i, lo:b].sum() + nf[i, lo:b].sum(), 1) for i in range(n_seeds)
             if ns[i, lo:b].sum() + nf[i, lo:b].sum() > 0]
        bins.append(np.mean(r))
    assert abs(s["at_1e5"] - np.mean(bins)) < 1e-12
    # the intervals are over seeds: the second half's brackets the seeds' mean and lies within their range
    lo, hi = s["second_half_ci95"]
    assert min(per_seed) <= lo <= np.mean(per_seed) <= hi <= max(per_seed)
    lo, hi = s["at_1e5_ci95"]
    assert 0.0 <= lo <= hi <= 1.0


def test_bootstrap_ci_against_a_plain_resampling():
    from imrl_jax.analysis.results import bootstrap_ci

    x = np.array([3.0, 7.0, 4.0, 9.0, 5.0, 6.0, 2.0, 8.0])
    lo, hi = bootstrap_ci(x, n_resamples=20_000)
    rng = np.random.default_rng(1)  # a plain percentile bootstrap, written out
    means = x[rng.integers(0, len(x), (20_000, len(x)))].mean(1)
    ref_lo, ref_hi = np.percentile(means, [2.5, 97.5])
    assert lo < x.mean() < hi
    assert abs(lo - ref_lo) < 0.15 and abs(hi - ref_hi) < 0.15
    assert bootstrap_ci([np.nan, 4.0]) == (4.0, 4.0)
    assert all(np.isnan(v) for v in bootstrap_ci([np.nan]))
    with pytest.raises(ValueError, match="level"):
        bootstrap_ci(x, level=1.5)


def test_fig7_window_stats_against_flat():
    from scipy import stats

    from imrl_jax.analysis.fig7 import window_stats

    rng = np.random.default_rng(0)
    flat = rng.normal(5_000.0, 300.0, (8, 200))
    better = rng.normal(3_000.0, 300.0, (8, 200))
    better[0, 10] = np.nan  # an unfinished episode is left out of its seed's mean
    w = window_stats(better, flat, 0, 100)
    seed_means = np.nanmean(better[:, :100], axis=1)
    assert w["mean"] == pytest.approx(seed_means.mean())
    assert w["ci95"][0] < w["mean"] < w["ci95"][1]
    assert w["diff"] == pytest.approx(seed_means.mean() - flat[:, :100].mean(1).mean())
    assert w["diff_ci95"][1] < 0 and w["separated"]
    assert w["p_welch"] == pytest.approx(stats.ttest_ind(seed_means, flat[:, :100].mean(1), equal_var=False).pvalue)
    same = window_stats(flat[:4], flat[4:], 100, 200)  # two halves of one distribution
    assert same["diff_ci95"][0] < 0 < same["diff_ci95"][1] and not same["separated"]
    assert set(window_stats(flat, None, 0, 50)) == {"mean", "ci95"}

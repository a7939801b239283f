"""Statistics of results: mean and standard error over seeds, bootstrap confidence intervals. Results folders:
`imrl_jax.files`."""

from __future__ import annotations

import warnings

import numpy as np


def mean_sem(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error of the mean over `axis`, ignoring NaN (SEM = std with ddof=1 / sqrt(n), n the
    finite entries; 0 where n = 1, NaN where n = 0)."""
    x = np.asarray(x, dtype=np.float64)
    n = np.sum(np.isfinite(x), axis=axis)
    with warnings.catch_warnings():  # all-NaN slices give NaN on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(x, axis=axis)
        sem = np.nanstd(x, axis=axis, ddof=1) / np.sqrt(np.maximum(n, 1))
    return mean, np.where(n == 1, 0.0, sem)


def bootstrap_ci(x, level: float = 0.95, n_resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of the finite entries of x (1-D, e.g. one value per seed), with
    scipy.stats.bootstrap. One finite value gives (x, x); none gives (NaN, NaN)."""
    from scipy import stats

    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    v = np.asarray(x, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size == 1 or np.all(v == v[0]):
        return float(v[0]), float(v[0])
    res = stats.bootstrap((v,), np.mean, confidence_level=level, n_resamples=n_resamples, method="percentile",
                          random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)

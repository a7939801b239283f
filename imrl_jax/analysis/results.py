"""Statistics of results: mean and standard error over seeds. Results folders: `imrl_jax.files`."""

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

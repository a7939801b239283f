import math

import numpy as np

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

"""Figure 10's statistics (paper §4.2.3): learning curves of return per episode over seeds, smoothed; mean ± SEM,
95 % confidence intervals; episodes to 90 % of the best return; spread across seeds; the final gap."""

from __future__ import annotations

import numpy as np
from scipy import stats

from imrl_jax.analysis.results import mean_sem

SMOOTH = 20  # [D] episodes of the moving average the criteria are read on (Fig. 10's smoothing is not stated)
FINAL = 50  # [D] the last episodes whose smoothed mean is "the end" of a curve


def smooth(returns: np.ndarray, window: int = SMOOTH) -> np.ndarray:
    """Trailing moving average along the last axis (the first window−1 entries average what there is)."""
    x = np.asarray(returns, np.float64)
    c = np.cumsum(np.nan_to_num(x), axis=-1)
    n = np.arange(1, x.shape[-1] + 1)
    out = c.copy()
    out[..., window:] = c[..., window:] - c[..., :-window]
    return out / np.minimum(n, window)


def ci95(x: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and the half-width of its 95 % t confidence interval over `axis`."""
    m, se = mean_sem(x, axis)
    n = np.sum(np.isfinite(x), axis=axis)
    return m, se * stats.t.ppf(0.975, np.maximum(n - 1, 1))


def episodes_to(curve: np.ndarray, level: float) -> int | None:
    """First episode (1-based) at which `curve` (episodes,) reaches `level`; None if it never does."""
    hit = np.flatnonzero(np.asarray(curve) >= level)
    return int(hit[0]) + 1 if hit.size else None


def compare(skill: np.ndarray, flat: np.ndarray, fraction: float = 0.9) -> dict:
    """Fig. 10's criteria for one target: skill (seeds, E1), flat (seeds, E2) returns per episode.

    best = the highest smoothed mean return of either agent; `to_90` the episodes each needs to reach
    fraction × best (smoothed mean); `spread` the mean over the first min(E1, E2) episodes of the standard
    deviation across seeds of the smoothed returns; `final` each agent's smoothed mean over its last FINAL
    episodes, and whether flat ends within 10 % of the skill agent."""
    s_m, f_m = smooth(skill).mean(0), smooth(flat).mean(0)
    best = float(max(s_m.max(), f_m.max()))
    level = fraction * best if best > 0 else best / fraction
    e = min(skill.shape[1], flat.shape[1])
    spread = {k: float(np.nanstd(smooth(x)[:, :e], axis=0, ddof=1).mean()) for k, x in (("skill", skill),
                                                                                           ("flat", flat))}
    final = {"skill": float(s_m[-FINAL:].mean()), "flat": float(f_m[-FINAL:].mean())}
    return {
        "best": best, "level": level,
        "to_90": {"skill": episodes_to(s_m, level), "flat": episodes_to(f_m, level)},
        "spread": spread, "final": final,
        "flat_within_10pct": bool(abs(final["flat"] - final["skill"]) <= 0.1 * abs(final["skill"])),
        "skill_faster": bool(episodes_to(s_m, level) is not None and (
            episodes_to(f_m, level) is None or episodes_to(s_m, level) < episodes_to(f_m, level))),
        "skill_less_spread": bool(spread["skill"] < spread["flat"]),
    }

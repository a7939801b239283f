"""Figures of the developmental period (paper Figs. 5 and 6) from `Results` of `run_development`."""

from __future__ import annotations

import warnings
from collections.abc import Mapping

import numpy as np

from imrl_jax.analysis.results import bootstrap_ci, mean_sem

MOTIVATION_LABELS = {"novelty": "Novelty", "prediction_error": "Prediction error",
                     "competence_progress": "Competence progress"}
PAPER_MOTIVATIONS = ("novelty", "prediction_error")  # the paper's two (§3.3); others have no paper numbers
PAPER_SUCCESS_AT_1E5 = {"novelty": 0.8, "prediction_error": 0.7}  # paper §4.1.2, Fig. 5
PAPER_INITIAL_SUCCESS = 0.25  # paper §4.1.2: "approximately 0.25" at first (for the paper's two motivations)


def binned_success_ratio(res, bin_steps: int = 5_000) -> tuple[np.ndarray, np.ndarray]:
    """Pooled skill success ratio per seed in bins of `bin_steps`: (bin ends (B,), ratios (S, B), NaN where no
    skill ended in a bin)."""
    w = int(res.config.window)
    if bin_steps % w:
        raise ValueError(f"bin_steps={bin_steps} must be a multiple of the metric window {w}")
    k = bin_steps // w
    ns, nf = res.metrics["n_successes"], res.metrics["n_failures"]
    nb = ns.shape[1] // k
    s = ns[:, : nb * k].reshape(ns.shape[0], nb, k).sum(-1)
    f = nf[:, : nb * k].reshape(nf.shape[0], nb, k).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(s + f > 0, s / np.maximum(s + f, 1), np.nan)
    return np.arange(1, nb + 1) * bin_steps, ratio


def binned_explore_share(res, bin_steps: int = 5_000) -> tuple[np.ndarray, np.ndarray]:
    """Share of option choices that chose the exploration option, per seed in bins: (bin ends, (S, B))."""
    w = int(res.config.window)
    k = bin_steps // w
    n = res.metrics["n_choices"]
    explore = np.nan_to_num(res.metrics["explore_share"]) * n
    nb = n.shape[1] // k
    e = explore[:, : nb * k].reshape(n.shape[0], nb, k).sum(-1)
    t = n[:, : nb * k].reshape(n.shape[0], nb, k).sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(t > 0, e / np.maximum(t, 1), np.nan)
    return np.arange(1, nb + 1) * bin_steps, share


def _nanmean0(x: np.ndarray) -> np.ndarray:
    """Mean over seeds (axis 0) ignoring NaN; NaN, without a warning, where no seed has a value."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=0)


def _k_ticks(ax) -> None:
    """Step axis in thousands ("50k"), so that long runs' tick labels do not run together."""
    from matplotlib.ticker import FuncFormatter

    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0"))


def draw_success(ax, results: Mapping[str, object], bin_steps: int = 5_000) -> None:
    """Fig. 5 into `ax`: per entry of `results` (name -> development `Results`) the mean ± SEM over seeds of the
    success ratio in bins of `bin_steps`."""
    for name, res in results.items():
        x, r = binned_success_ratio(res, bin_steps)
        m, e = mean_sem(r)
        ax.plot(x, m, label=MOTIVATION_LABELS.get(name, name))
        ax.fill_between(x, m - e, m + e, alpha=0.25)
    ax.set_xlabel("developmental steps")
    _k_ticks(ax)
    ax.set_ylabel("skill success ratio")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    n = len(next(iter(results.values())).seeds)
    ax.set_title(f"Success ratio of learned skills (mean ± SEM, {n} seeds)")


def draw_explore(axes, results: Mapping[str, object], bin_steps: int = 5_000) -> None:
    """Fig. 6 into `axes` (one per entry of `results`): the seed-mean share of option choices that explore, and
    its complement, the share that practises a skill."""
    for ax, (name, res) in zip(axes, results.items(), strict=True):
        x, share = binned_explore_share(res, bin_steps)
        m = _nanmean0(share)
        ax.plot(x, m, label="Exploration")
        ax.plot(x, 1 - m, label="Skill learning")
        ax.set_ylim(0, 1)
        ax.set_xlabel("developmental steps")
        _k_ticks(ax)
        ax.set_ylabel("share of option choices")
        ax.set_title(MOTIVATION_LABELS.get(name, name))
        ax.grid(alpha=0.3)
        ax.legend()


def plot_success(results: Mapping[str, object], path, bin_steps: int = 5_000) -> None:
    """Fig. 5: mean ± SEM success ratio of the discovered skills over the developmental period."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    draw_success(ax, results, bin_steps)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_explore(results: Mapping[str, object], path, bin_steps: int = 5_000) -> None:
    """Fig. 6: share of option choices that explore vs practise a skill (mean over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.6), squeeze=False)
    draw_explore(axes[0], results, bin_steps)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def success_summary(res, bin_steps: int = 5_000, min_endings: int = 20) -> dict[str, float]:
    """Key numbers of Fig. 5 for one motivation: the seed-mean success ratio in the first bin where the seeds
    together ended at least `min_endings` skill executions (a bin with one lucky ending would say 1.0), the mean
    over the bins around 10⁵ steps (90k-110k], and the last bin."""
    x, r = binned_success_ratio(res, bin_steps)
    m = _nanmean0(r)
    k = bin_steps // int(res.config.window)
    ends = res.metrics["n_successes"] + res.metrics["n_failures"]
    pooled = ends[:, : len(x) * k].reshape(ends.shape[0], len(x), k).sum(axis=(0, 2))
    enough = np.flatnonzero((pooled >= min_endings) & np.isfinite(m))
    finite = np.flatnonzero(np.isfinite(m))
    first = float(m[enough[0]]) if enough.size else float("nan")
    near = (x > 90_000) & (x <= 110_000)
    at_1e5 = float(np.nanmean(m[near])) if np.any(near & np.isfinite(m)) else float("nan")
    # Single bins hold tens of skill endings per seed, so they swing by ±0.3 between runs; the second half of the
    # run pooled per seed (all its successes over all its endings), then mean ± SEM over seeds, is steadier.
    per_seed = second_half_per_seed(res)
    mean, sem = mean_sem(per_seed)
    # 95 % percentile-bootstrap intervals over seeds: each seed's mean over the bins around 10⁵, and its second half
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a seed with no ending near 10⁵ gives NaN, left out
        seed_1e5 = np.nanmean(r[:, near], axis=1) if np.any(near) else np.full(r.shape[0], np.nan)
    return {"initial": first, "initial_step": int(x[enough[0]]) if enough.size else -1, "at_1e5": at_1e5,
            "at_1e5_ci95": list(bootstrap_ci(seed_1e5)),
            "final": float(m[finite[-1]]) if finite.size else float("nan"),
            "second_half": float(mean), "second_half_sem": float(sem),
            "second_half_ci95": list(bootstrap_ci(per_seed))}


def second_half_per_seed(res) -> np.ndarray:
    """Each seed's pooled success ratio over the second half of the run (its successes over its skill endings):
    (S,), NaN for a seed without an ending there."""
    ns, nf = res.metrics["n_successes"], res.metrics["n_failures"]
    half = ns.shape[1] // 2
    succ, ends = ns[:, half:].sum(axis=1), (ns + nf)[:, half:].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ends > 0, succ / np.maximum(ends, 1), np.nan)


def paper_pairs(names) -> list[tuple[str, str]]:
    """The pairs (a, b) of motivations among `names` whose difference a − b Figures 5 and 6 test: prediction error
    against novelty (the paper's comparison), and every other motivation against each of the paper's two."""
    names = list(names)
    pairs = [("prediction_error", "novelty")] if set(PAPER_MOTIVATIONS) <= set(names) else []
    return pairs + [(a, b) for a in names if a not in PAPER_MOTIVATIONS for b in PAPER_MOTIVATIONS if b in names]


def welch(a, b) -> dict[str, float]:
    """Difference of the means of per-seed values a − b (NaN left out) and Welch's t-test p-value."""
    from scipy import stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        p = float(stats.ttest_ind(a, b, equal_var=False, nan_policy="omit").pvalue)
        return {"diff": float(np.nanmean(a) - np.nanmean(b)), "welch_p": p}


def plot_agent_graphs(res, path, seed_index: int = 0) -> None:
    """The agent's transition graphs kept at `res.graphs` steps (paper Fig. 4), one column per step: Isomap
    embedding coloured by valley (top) and by OGAHC cluster (bottom), for one seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from imrl_jax.analysis.plots import plot_transition_graph

    steps = sorted(res.graphs)
    if not steps:
        return
    fig, axes = plt.subplots(2, len(steps), figsize=(4 * len(steps), 8), squeeze=False)
    for j, step in enumerate(steps):
        rec = res.graphs[step][seed_index]
        n = rec["nodes"].shape[0]
        graph = graph_from_record(rec)
        _, pos = plot_transition_graph(graph, rec["valley"], ax=axes[0, j], label_name="valley")
        axes[0, j].set_title(f"{step} steps: {n} nodes, coloured by valley")
        plot_transition_graph(graph, rec["labels"], ax=axes[1, j], positions=pos, label_name="cluster")
        axes[1, j].set_title(f"coloured by OGAHC cluster ({len(set(rec['labels'].tolist()))})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def graph_from_record(rec: Mapping[str, np.ndarray]):
    """The `TransitionGraph` of one kept graph record (`Results.graphs[step][seed]`: nodes (n, 4) scaled, edges
    (2, m) node indices, edge_counts (m,) transitions per edge); one action, as the pictures ignore actions."""
    from imrl_jax.graph.transition_graph import TransitionGraph

    reps = np.asarray(rec["edge_counts"]).astype(int)
    edges = np.asarray(rec["edges"])
    return TransitionGraph.from_edges(
        np.asarray(rec["nodes"], np.float64), np.repeat(edges[0], reps), np.repeat(edges[1], reps),
        np.zeros(int(reps.sum()), int), 1,
    )

"""Figures 5 and 6 of the paper: the developmental period on the multi-valley, novelty vs prediction error.

    python experiments/paper/fig5_fig6_development.py           # 10 seeds x 150 000 steps, both motivations
    python experiments/paper/fig5_fig6_development.py --seeds 4 --steps 60000
    python experiments/paper/fig5_fig6_development.py --motivations novelty prediction_error competence_progress
    python experiments/paper/fig5_fig6_development.py --executor ray --ray-address head:6379   # on a Ray cluster

Runs (or loads finished runs from results/development/) and writes results/fig5_fig6/{fig5_success.png,
fig6_explore.png, summary.json}, printing the paper's numbers beside the measured ones ("–" for a motivation the
paper did not run); a motivation beyond the paper's two is compared with each of them (Welch's t-test over seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np
from tqdm import tqdm

from imrl_jax import files
from imrl_jax.agents.development import DevelopmentConfig
from imrl_jax.analysis import figures
from imrl_jax.analysis.results import bootstrap_ci
from imrl_jax.config import with_overrides
from imrl_jax.motivation.base import REGISTRY
from imrl_jax.runtime import executor as EX
from imrl_jax.runtime.development import run_or_load

MOTIVATIONS = ("novelty", "prediction_error")  # the default: the paper's two (any of base.REGISTRY may be given)


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10, help="number of seeds (default 10, as in the paper)")
    ap.add_argument("--steps", type=int, default=150_000, help="developmental steps (default 150 000)")
    ap.add_argument("--motivations", nargs="+", default=list(MOTIVATIONS), choices=list(REGISTRY))
    ap.add_argument("--out", default="results/fig5_fig6")
    ap.add_argument("--runs", default="results/development", help="where the runs are cached")
    EX.add_arguments(ap)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a DevelopmentConfig value (dotted, repeatable), e.g. --set options.init_value=0")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.steps < 1 or (args.processes is not None and args.processes < 1):
        ap.error(f"--seeds, --steps and --processes must be >= 1, got {args.seeds}, {args.steps}, {args.processes}")
    try:  # the config's checks before any work
        base = with_overrides(DevelopmentConfig.for_steps(args.steps), args.set)
    except (TypeError, ValueError) as e:
        ap.error(str(e))

    out = Path(args.out)
    try:  # before any work
        files.check_writable(out)
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    with EX.from_arguments(ap, args) as ex:  # an unknown backend or unreachable Ray address stops here
        for m in tqdm(args.motivations, desc="development", unit="motivation"):
            cfg = dataclasses.replace(base, motivation=m)
            results[m] = run_or_load(cfg, range(args.seeds), root=args.runs, executor=ex)

    figures.plot_success(results, out / "fig5_success.png")
    figures.plot_explore(results, out / "fig6_explore.png")

    summary = {}
    wd = max([17, *(len(m) for m in results)])  # the name column (17: the paper's two, as before)
    print("\nFigure 5 (skill success ratio)            " + " " * (wd - 17) + "paper    measured")
    for m, res in results.items():
        s = figures.success_summary(res)
        n_skills = res.metrics["n_skills"][:, -1]
        summary[m] = {**s, "final_skills_per_seed": n_skills.tolist(), "timings": res.timings}
        initial = figures.PAPER_INITIAL_SUCCESS if m in figures.PAPER_MOTIVATIONS else None
        print(f"  {m:{wd}s} initial                  {paper(initial)}    {s['initial']:5.2f}"
              f"  (first 5k bin with >= 20 skill endings: {s['initial_step'] // 1000}k)")
        print(f"  {m:{wd}s} around 1e5 steps         {paper(figures.PAPER_SUCCESS_AT_1E5.get(m))}    "
              f"{s['at_1e5']:5.2f}")
        print(f"  {m:{wd}s} around 1e5, 95 % CI           [{s['at_1e5_ci95'][0]:.2f}, {s['at_1e5_ci95'][1]:.2f}]")
        lo, hi = s["second_half_ci95"]
        print(f"  {m:{wd}s} second half, pooled       –       {s['second_half']:5.2f} ± {s['second_half_sem']:.2f} "
              f"(SEM), 95 % CI [{lo:.2f}, {hi:.2f}]")
        print(f"  {m:{wd}s} skills at the end        {paper(8)}    {' '.join(str(int(k)) for k in n_skills)}")
    print("\nFigure 6 (share of choices that explore, mean over seeds)")
    for m, res in results.items():
        x, share = figures.binned_explore_share(res)
        m_share = np.nanmean(share, axis=0)
        pick = [i for i in range(len(x)) if x[i] in (5_000, 20_000, 50_000, 100_000, 150_000)]
        summary[m]["explore_share"] = {int(x[i]): float(m_share[i]) for i in pick}
        print(f"  {m:{wd}s} " + "  ".join(f"{int(x[i]) // 1000}k: {m_share[i]:.2f}" for i in pick))
        # after the first skills (the paper: prediction error explores more): each seed's mean share from 20k on
        per_seed = np.nanmean(share[:, x >= 20_000], axis=1)
        summary[m]["explore_after_20k"] = {"mean": float(np.nanmean(per_seed)), "ci95": list(bootstrap_ci(per_seed)),
                                           "per_seed": per_seed.tolist()}
        lo, hi = summary[m]["explore_after_20k"]["ci95"]
        print(f"  {m:{wd}s} steps 20k-{int(x[-1]) // 1000}k: {np.nanmean(per_seed):.2f} [95 % CI {lo:.2f}, {hi:.2f}]")
    for a, b in figures.paper_pairs(results):
        w = figures.welch(summary[a]["explore_after_20k"]["per_seed"], summary[b]["explore_after_20k"]["per_seed"])
        if (a, b) == ("prediction_error", "novelty"):  # the paper's comparison, under its earlier key
            summary["explore_pe_minus_novelty"] = w
            print(f"  prediction error − novelty, from 20k: {w['diff']:+.2f} (Welch p = {w['welch_p']:.3f}; "
                  "the paper: prediction error explores more)")
            continue
        summary[f"explore_{a}_minus_{b}"] = w
        print(f"  {a} − {b}, from 20k: {w['diff']:+.2f} (Welch p = {w['welch_p']:.3f})")
        h = figures.welch(figures.second_half_per_seed(results[a]), figures.second_half_per_seed(results[b]))
        summary[f"second_half_{a}_minus_{b}"] = h
        print(f"  {a} − {b}, success ratio over the second half: {h['diff']:+.2f} (Welch p = {h['welch_p']:.3f})")
    files.write_json(out / "summary.json", summary)
    print(f"\nwrote {out / 'fig5_success.png'}, {out / 'fig6_explore.png'}, {out / 'summary.json'}")


def paper(value) -> str:
    """A paper number in the table's 5-wide column; "–" where the paper has none (a motivation it did not run)."""
    if value is None:
        return f"{'–':>5s}"
    return f"{value:5d}" if isinstance(value, int) else f"{value:5.2f}"


if __name__ == "__main__":
    main()

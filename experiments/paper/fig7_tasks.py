"""Figure 7 of the paper: the task phase on the multi-valley (12 tasks, 5 000 episodes), skills from developmental
periods of 10 000 … 150 000 steps under novelty and prediction error, against the "No skills" flat agent.

    python experiments/paper/fig7_tasks.py                    # 10 seeds, 5 000 episodes, all settings
    python experiments/paper/fig7_tasks.py --quick            # smoke run: 2 seeds, 30 episodes, 10 000 dev steps
    python experiments/paper/fig7_tasks.py --seeds 4 --episodes 1000 --dev-steps 10000 50000
    python experiments/paper/fig7_tasks.py --motivations novelty prediction_error competence_progress   # a panel each

The defaults read the paper with the deviations of docs/tasks.md (discount 0.999 for the skills and every learner
of the task phase, a fresh task from rest after a timeout); the paper's stated values instead:

    python experiments/paper/fig7_tasks.py --dev-set options.gamma=null --task-set options.gamma=null \
        --task-set qlearning.gamma=0.99 --flat-set qlearning.gamma=0.99 \
        --task-set protocol.timeout_reset=false --flat-set protocol.timeout_reset=false --out results/fig7_paper

Development snapshots come from imrl_jax.runtime.development.run_or_load (cached under --runs); each task-phase run
is cached under --out/<setting>/. While a task-phase call runs, its lanes' state is kept in
--out/checkpoint_<settings>.npz (every 5 minutes): the same command started again after an interruption continues
from there. The lanes of every setting run through batches of --pool-batch lanes on the executor's workers
(--batch pool, the default: a finished lane's slot goes to the next lane of the queue, imrl_jax.runtime.lane_pool,
and lanes with fewer skills than valleys, or none, batch apart; finished lanes are kept in
--out/<setting>/lane_<k>.npz and the started lanes' states in --out/pool_checkpoint.npz). --executor local (the
default) runs one process per core; --executor ray the workers of a Ray cluster (--ray-address or RAY_ADDRESS, else
a local Ray); the numbers are the same. A setting whose lanes start from the same skills as another's is run once.
Writes --out/fig7_tasks.png and summary.json and prints the paper's statements beside the measured numbers
(--quick writes to --out if given, else to results/fig7_quick).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from imrl_jax import files
from imrl_jax.agents import skills as S
from imrl_jax.agents.baselines import estimate_optimal_steps
from imrl_jax.agents.development import DevelopmentConfig
from imrl_jax.agents.flat import FlatConfig
from imrl_jax.agents.protocol import PhaseConfig, TaskResults, load_task_results, task_identity
from imrl_jax.agents.skill_agent import TaskConfig
from imrl_jax.analysis.fig7 import PAPER, episode_windows, smooth, synthetic_snapshot, window_stats
from imrl_jax.analysis.results import mean_sem
from imrl_jax.config import with_overrides
from imrl_jax.envs.multivalley import EnvParams
from imrl_jax.motivation.base import REGISTRY
from imrl_jax.runtime import executor as EX
from imrl_jax.runtime import lane_pool as LP
from imrl_jax.runtime.development import run_or_load
from imrl_jax.runtime.tasks import run_flat, run_tasks_batch

MOTIVATIONS = ("novelty", "prediction_error")  # the default: the paper's two (any of base.REGISTRY may be given)
DEV_STEPS = (10_000, 30_000, 50_000, 100_000, 150_000)


def load_same_config(folder: Path, config, skills: str | None = None, seeds=None) -> TaskResults:
    """Finished results from `folder`, refusing results of another config, of lanes that started from other skills
    (`skills`: the skills digest of the snapshot, `agents.skills.skills_digest`) or of other seeds: they would mix
    into the figure silently. The folder's files must agree with each other (`protocol.load_task_results`)."""
    try:
        return load_task_results(folder, config, skills=skills, seeds=seeds)
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None


def claim(folder: Path, config, seeds, skills: str | None = None) -> bool:
    """Make `folder` this setting's before any work (`files.claim`); another run's folder stops the script with the
    reason. Returns True where the setting is finished there."""
    try:
        return files.claim(folder, task_identity(config, seeds, skills))
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None


def cached(folder: Path, run, config, seeds):
    """The finished results in `folder` if they were made with `config` (`load_same_config`), else run and save."""
    if files.is_finished(folder):
        return load_same_config(folder, config, seeds=seeds), True
    claim(folder, config, seeds)
    res = run()
    res.save(folder)
    return res, False


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10, help="seeds per setting (default 10, as in the paper)")
    ap.add_argument("--episodes", type=int, default=5_000, help="episodes (default 5 000, as in the paper)")
    ap.add_argument("--dev-steps", type=int, nargs="+", default=list(DEV_STEPS), help="developmental lengths")
    ap.add_argument("--motivations", nargs="+", default=list(MOTIVATIONS), choices=list(REGISTRY))
    ap.add_argument("--max-episode-steps", type=int, default=10_000, help="episode cap (paper: 10⁴)")
    ap.add_argument("--smooth", type=int, default=50, help="moving-average width in episodes for the plot")
    ap.add_argument("--batch", choices=("pool", "all"), default="pool",
                    help="pool: every setting's lanes through full batches on the executor's workers, a finished "
                         "lane's slot taken by the next lane (imrl_jax.runtime.lane_pool); all: all skill settings "
                         "in one vmapped call in this process")
    ap.add_argument("--pool-batch", type=int, default=LP.POOL_BATCH,
                    help=f"lanes per batch with --batch pool (default {LP.POOL_BATCH})")
    ap.add_argument("--no-flat", action="store_true", help="skip the flat agent")
    ap.add_argument("--out", default=None,
                    help="results folder (default results/fig7; with --quick, results/fig7_quick)")
    ap.add_argument("--dev-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a DevelopmentConfig value (dotted, repeatable), e.g. --dev-set options.init_value=0")
    ap.add_argument("--task-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a TaskConfig value (dotted, repeatable), e.g. --task-set options.intra_option=true")
    ap.add_argument("--flat-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a FlatConfig value (dotted, repeatable), e.g. --flat-set qlearning.gamma=0.999")
    ap.add_argument("--runs", default="results/development", help="where development runs are cached")
    ap.add_argument("--skills-reference", action="append", default=[], metavar="FILE",
                    help="reference.json of experiments/studies/skills_reference.py (repeatable): what the skill "
                         "agent reaches on each task pair alone, drawn as a second reference line")
    EX.add_arguments(ap)
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 seeds, 30 episodes, 10 000 dev steps")
    ap.add_argument("--bench", type=int, default=0, metavar="STEPS",
                    help="only measure throughput: STEPS steps per lane for 10 and 100 lanes, then exit")
    args = ap.parse_args(argv)
    for name in ("seeds", "episodes", "max_episode_steps", "smooth", "pool_batch"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.processes is not None and args.processes < 1:
        ap.error(f"--processes must be >= 1, got {args.processes}")
    if args.bench < 0:
        ap.error(f"--bench must be >= 0, got {args.bench}")
    if args.bench:
        return bench(args.bench, args.runs)
    if args.quick:
        args.seeds, args.episodes, args.dev_steps, args.max_episode_steps = 2, 30, [10_000], 2_000
        args.smooth = 5
    if args.out is None:
        args.out = "results/fig7_quick" if args.quick else "results/fig7"
    try:  # refuse bad overrides before any work
        with_overrides(DevelopmentConfig(), args.dev_set)
        with_overrides(TaskConfig(), args.task_set)
        with_overrides(FlatConfig(), args.flat_set)
    except (TypeError, ValueError) as e:
        ap.error(str(e))
    for d in args.dev_steps:
        if d < 5_000 or d % 5_000:
            raise SystemExit(f"--dev-steps must be multiples of 5 000 (the discovery period), got {d}")
    out = Path(args.out)
    try:
        files.check_writable(out)  # before any work
    except files.FileFormatError as e:
        raise SystemExit(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    files.clean_stray_tmp(out)
    ex = EX.from_arguments(ap, args)  # an unknown backend or an unreachable Ray address stops here, within seconds
    try:
        run_figure(args, out, ex)
    finally:
        ex.close()


def run_figure(args, out: Path, ex) -> None:
    """The figure's runs on executor `ex`, its plot and summary."""
    seeds = list(range(args.seeds))
    env = EnvParams(max_steps_in_episode=args.max_episode_steps)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}

    # Development snapshots: the default config (150 000 steps) shares its cache with Figures 5 and 6.
    snapshots = {}
    t0 = time.perf_counter()
    for m in tqdm(args.motivations, desc="development", unit="motivation"):
        dev_steps = sorted(set(args.dev_steps))
        default = DevelopmentConfig()
        if set(dev_steps) <= set(default.snapshot_steps) and max(dev_steps) == default.total_steps:
            cfg = DevelopmentConfig(motivation=m)
        else:
            cfg = DevelopmentConfig.for_steps(max(dev_steps), motivation=m, snapshot_steps=tuple(dev_steps))
        cfg = with_overrides(cfg, args.dev_set)
        res = run_or_load(cfg, seeds, root=args.runs, executor=ex)
        for d in dev_steps:
            snapshots[(m, d)] = Path(res.folder) / f"snapshot_{d}.npz"
            if not snapshots[(m, d)].exists():
                raise SystemExit(f"missing snapshot {snapshots[(m, d)]}; delete {res.folder} to rerun development")
    timings["development_s"] = time.perf_counter() - t0

    # Task phase over the skills.
    tcfg = with_overrides(TaskConfig(protocol=PhaseConfig(n_episodes=args.episodes, env=env)), args.task_set)
    results: dict[str, TaskResults] = {}
    t0 = time.perf_counter()
    keys = [(m, d) for m in args.motivations for d in sorted(set(args.dev_steps))]
    labels = {k: f"{k[0]}_{k[1]}" for k in keys}
    # Each setting's folder names the skills its lanes start from (their digest): results made from other skills
    # (another --dev-set, other development runs) are refused, not reused.
    digests = {k: S.skills_digest(snapshots[k], seeds, tcfg) for k in keys}
    todo = [k for k in keys if not files.is_finished(out / labels[k])]
    for k in keys:
        if k not in todo:
            results[labels[k]] = load_same_config(out / labels[k], tcfg, digests[k], seeds)
    for k in todo:  # every folder this run writes is checked before any setting runs
        claim(out / labels[k], tcfg, seeds, digests[k])
    # A setting whose lanes start from the same skills as another's (e.g. both motivations at 10 000 steps when no
    # seed had an established skill by then) gives the same results: it is run once and copied.
    same_as, by_digest = {}, {}
    for k in todo:
        d = digests[k]
        if d in by_digest:
            same_as[k] = by_digest[d]
            print(f"{labels[k]}: same skills as {labels[by_digest[d]]}; its results are reused")
        else:
            by_digest[d] = k
    to_run = [k for k in todo if k not in same_as]
    groups = [to_run] if args.batch == "all" and to_run else [[k] for k in to_run]
    fcfg = with_overrides(FlatConfig(protocol=PhaseConfig(n_episodes=args.episodes, env=env)), args.flat_set)
    if not args.no_flat:
        if files.is_finished(out / "flat"):
            load_same_config(out / "flat", fcfg, seeds=seeds)
        else:
            claim(out / "flat", fcfg, seeds)
    # Longest first, so that the lanes balance over the workers: short developmental periods give the longest
    # episodes, prediction error's longer than novelty's (docs/tasks.md); flat steps fastest.
    order = sorted(to_run, key=lambda k: (k[1], k[0] != "prediction_error"))
    flat_todo = not args.no_flat and not files.is_finished(out / "flat")
    timings["processes"] = ex.workers if args.batch == "pool" else 1
    if args.batch == "pool" and (to_run or flat_todo):
        run_pool_figure(tcfg, fcfg, [(labels[k], snapshots[k]) for k in order], seeds, out, ex,
                        args.pool_batch, flat=flat_todo, digests={labels[k]: digests[k] for k in order})
        for k in to_run:
            results[labels[k]] = load_same_config(out / labels[k], tcfg, digests[k], seeds)
        groups = []
    for group in groups:
        names = [labels[k] for k in group]
        # An interrupted call continues from this file when the same command is run again.
        runs = run_tasks_batch(tcfg, [(snapshots[k], seeds, seeds) for k in group], names,
                                 checkpoint=out / f"checkpoint_{'+'.join(names)}.npz")
        for k, r in zip(group, runs, strict=True):
            r.save(out / labels[k], skills=digests[k])
            results[labels[k]] = r
    for k, src in same_as.items():
        r = load_same_config(out / labels[src], tcfg, digests[src], seeds)
        r.config, r.label = tcfg, labels[k]
        r.save(out / labels[k], skills=digests[k])
        results[labels[k]] = r
    timings["skills_s"] = time.perf_counter() - t0

    if not args.no_flat:
        t0 = time.perf_counter()
        results["flat"], _ = cached(out / "flat", lambda: run_flat(fcfg, seeds, checkpoint=out / "checkpoint_flat.npz"),
                                    fcfg, seeds)
        timings["flat_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ref = estimate_optimal_steps(n_starts=100)
    timings["reference_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all

    summary = summarise(results, ref, args)
    summary["skills_reference"] = skills_references(args.skills_reference)
    summary["timings"] = timings
    summary["run_timings"] = {k: r.timings | {"total_steps": r.total_steps} for k, r in results.items()}
    files.write_json(out / "summary.json", summary)
    plot(results, ref, args, out / "fig7_tasks.png")
    print(f"\nwrote {out / 'fig7_tasks.png'} and {out / 'summary.json'}; wall time {timings['total_s']:.0f} s "
          f"(development {timings['development_s']:.0f} s, skills {timings['skills_s']:.0f} s, "
          f"flat {timings.get('flat_s', 0):.0f} s; {ex.workers} {ex.name} workers)")


def run_pool_figure(tcfg, fcfg, settings, seeds, out: Path, executor, batch: int, flat: bool,
                    digests: dict[str, str] | None = None) -> None:
    """The task phase of `settings` [(label, snapshot)] (and the flat agent) through the lane pool on `executor`
    (`lane_pool.run_pool`: the lanes in the order of `settings`, the flat agent a call of its own first), each setting
    collected into --out/<label>/ once its lanes are done. Lanes with fewer skills than valleys, and lanes without
    skills, batch apart, with capacities of their own (`lane_pool.lane_group`). The started lanes' states are kept in
    --out/pool_checkpoint.npz, so the same command after an interruption goes on from there. digests: per setting,
    the skills digest of its snapshot (part of its folder's identity; each folder is claimed before any lane runs)."""
    import shutil
    import tempfile

    groups: dict[str, list[str]] = {}  # per setting, its lanes' groups (`lane_pool.lane_group`)
    parts_of_group: dict[str, list] = {}
    for lab, snap in settings:
        snapshot = S.read_snapshot(snap)
        for i in range(len(seeds)):
            part = S.skills_from_snapshot(snapshot, i, tcfg, str(snap))
            g = LP.lane_group(part, tcfg.protocol.n_valleys)
            groups.setdefault(lab, []).append(g)
            parts_of_group.setdefault(g, []).append(part)
    # Each group's option and cluster capacities are those of its own lanes.
    n_valleys = tcfg.protocol.n_valleys
    cap = {g: S.skills_capacity(p, n_valleys) for g, p in parts_of_group.items()} or {"": S.Capacity(1, 1, 1, 2)}
    del parts_of_group  # every lane's skills: not to be held while the workers run
    digests = digests or {}
    for lab, _ in settings:
        LP.claim_setting(tcfg, seeds, out / lab, digests.get(lab))
    items = [it for lab, snap in settings for it in LP.lane_items(lab, snap, seeds, out / lab, groups[lab])]
    print(f"lane pool: {len(items)} lanes over {executor.workers} {executor.name} workers, batch {batch}, capacities "
          + ", ".join(f"{g} ({sum(x == g for v in groups.values() for x in v)} lanes) {tuple(c)}"
                      for g, c in cap.items()), flush=True)
    # One compilation cache for the workers of this machine (same shapes, one compile); on a cluster each machine
    # makes the folder of this name for its own workers.
    cache = tempfile.mkdtemp(prefix="imrl-jax-fig7-cache-")
    try:
        LP.run_pool(tcfg, items, cap, executor, batch, checkpoint=out / "pool_checkpoint.npz",
                    flat=(fcfg, seeds, out / "flat") if flat else None, cache_dir=cache)
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    for lab, _ in settings:
        if not files.is_finished(out / lab):
            LP.collect(tcfg, lab, seeds, out / lab, skills=digests.get(lab))


def bench(steps: int, runs: str) -> None:
    """Lane-steps per second of both agents (compile excluded) for 10 and 100 lanes, on the largest cached
    150 000-step snapshot if there is one, else on a synthetic table of 400 nodes and 8 skills."""
    snap = None
    for p in sorted(Path(runs).glob("*/snapshot_150000.npz")):
        snap = S.read_snapshot(p)
        print(f"bench: skills of {p}")
        break
    if snap is None:
        snap = synthetic_snapshot()
        print("bench: synthetic snapshot (400 nodes, 8 skills)")
    n_dev = int(snap["option_w"].shape[0])
    chunk = min(steps, 20_000)
    steps = max(chunk, steps // chunk * chunk)
    for lanes in (10, 100):
        cap = PhaseConfig(n_episodes=100_000, chunk_steps=chunk, max_total_steps=steps)
        t = run_tasks_batch(TaskConfig(protocol=cap), [(snap, list(range(lanes)), [i % n_dev for i in range(lanes)])],
                              ["bench"], progress=False)[0]
        f = run_flat(FlatConfig(protocol=cap), list(range(lanes)), progress=False)
        print(f"  {lanes:3d} lanes x {steps} steps: skills {t.timings['steps_per_s_after_compile']:9.0f} lane-steps/s "
              f"(compile {t.timings['compile_s']:.1f} s), flat {f.timings['steps_per_s_after_compile']:9.0f} "
              f"lane-steps/s (compile {f.timings['compile_s']:.1f} s)", flush=True)


def summarise(results, ref, args) -> dict:
    windows = episode_windows(args.episodes)
    summary: dict = {"optimal_estimate": {"mean": ref["mean"], "per_task": ref["per_task"].tolist(),
                                          "method": "hand-made energy-pumping controller, best brake speed per task"}}
    print(f"\nReference line: controller estimate of the optimum {ref['mean']:.0f} steps per episode "
          f"(per task {np.round(ref['per_task']).astype(int).tolist()})")
    head = "  ".join(f"{a:>4d}-{b:<5d}" for a, b in windows)
    wd = max([24, *(len(k) for k in results)])  # the setting column (24 for the paper's two motivations, as before)
    print(f"\nFigure 7: mean steps per episode (mean over seeds ± SEM) by episode range\n  {'setting':{wd}s} {head}")
    means = {}
    for k, r in results.items():
        x = r.steps_per_episode
        row = []
        for a, b in windows:
            m, s = mean_sem(np.nanmean(x[:, a:b], axis=1))
            row.append((float(m), float(s)))
        means[k] = row
        flat = results["flat"].steps_per_episode if "flat" in results and k != "flat" else None
        summary[k] = {"windows": {f"{a}-{b}": {"mean": m, "sem": s, **window_stats(x, flat, a, b)}
                                  for (a, b), (m, s) in zip(windows, row, strict=True)},
                      "solved_share": float(np.mean(r.solved)), "unfinished": int(np.isnan(x).sum())}
        print(f"  {k:{wd}s} " + "  ".join(f"{m:6.0f}±{s:<4.0f}" for m, s in row))
    if "flat" in means:
        print("\nWhich settings beat flat (fewer steps, means over seeds) per episode range; paper's statement:")
        for k, row in means.items():
            if k == "flat":
                continue
            beats = ["yes" if m < means["flat"][i][0] else "no " for i, (m, _) in enumerate(row)]
            d = int(k.rsplit("_", 1)[1])
            claim = PAPER[10_000] if d < 30_000 else PAPER[30_000] if d < 50_000 else PAPER[50_000]
            summary[k]["beats_flat"] = beats
            print(f"  {k:{wd}s} " + "  ".join(f"{b:>11s}" for b in beats) + f"    paper: {claim}")
        print(f"  {'flat':{wd}s} final {means['flat'][-1][0]:.0f} steps vs optimum estimate {ref['mean']:.0f}"
              f"    paper: {PAPER['flat']}")
        print("\nSetting − flat, steps per episode: difference [95 % bootstrap CI over seeds], Welch p; * = the CI "
              "excludes 0")
        for k in means:
            if k == "flat":
                continue
            cells = []
            for a, b in windows:
                w = summary[k]["windows"][f"{a}-{b}"]
                cells.append(f"{w['diff']:+6.0f} [{w['diff_ci95'][0]:+.0f}, {w['diff_ci95'][1]:+.0f}] "
                             f"p={w['p_welch']:.2g}{'*' if w['separated'] else ' '}")
            print(f"  {k:{wd}s} " + "  ".join(cells))
    pairs = motivation_pairs(results, args.motivations, windows)
    if pairs:
        summary["motivation_pairs"] = pairs
        print("\nBetween motivations at the same developmental length: later − earlier, steps per episode "
              "[95 % bootstrap CI over seeds], Welch p; * = the CI excludes 0")
        for k, row in pairs.items():
            print(f"  {k:{wd + 12}s} " + "  ".join(
                f"{w['diff']:+6.0f} [{w['diff_ci95'][0]:+.0f}, {w['diff_ci95'][1]:+.0f}] p={w['p_welch']:.2g}"
                f"{'*' if w['separated'] else ' '}" for w in row.values()))
    return summary


def motivation_pairs(results, motivations, windows) -> dict:
    """{"<m2> - <m1> @ <steps>": {"a-b": window_stats of m2's skills against m1's}} for each pair of motivations
    (m1 before m2 in `motivations`) and each developmental length both ran."""
    out = {}
    lengths = sorted({int(k.rsplit("_", 1)[1]) for k in results if k != "flat"})
    for d in lengths:
        for i, m1 in enumerate(motivations):
            for m2 in motivations[i + 1:]:
                a, b = results.get(f"{m1}_{d}"), results.get(f"{m2}_{d}")
                if a is None or b is None:
                    continue
                out[f"{m2} - {m1} @ {d}"] = {f"{lo}-{hi}": window_stats(b.steps_per_episode, a.steps_per_episode,
                                                                         lo, hi) for lo, hi in windows}
    return out


def skills_references(paths, quiet: bool = False) -> dict:
    """{label: reference} from skills_reference.py's reference.json files (label: the snapshot's folder and step);
    a file that is not one stops the script naming it."""
    out = {}
    for p in paths:
        try:
            rep = files.read_json(Path(p))
            est, ci, snap = rep["skills"]["estimate"], rep["skills"]["ci95"], Path(rep["snapshot"])
        except (OSError, ValueError, KeyError, TypeError, files.FileFormatError) as e:
            raise SystemExit(f"--skills-reference {p}: not a reference.json of skills_reference.py ({e})") from None
        label = f"{snap.parent.name}/{snap.stem}"
        out[label] = {"estimate": float(est), "ci95": [float(c) for c in ci], "pairs": rep.get("pairs"),
                      "episodes": rep.get("episodes"), "last": rep.get("last"), "file": str(p)}
        if not quiet:
            print(f"Skills-alone reference ({label}): {est:.0f} [{ci[0]:.0f}, {ci[1]:.0f}] steps per episode, the "
                  f"skill agent on {len(rep.get('pairs') or [])} task pairs alone, last {rep.get('last')} of "
                  f"{rep.get('episodes')} episodes")
    return out


def plot(results, ref, args, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    motivations = [m for m in args.motivations]
    fig, axes = plt.subplots(1, len(motivations), figsize=(6 * len(motivations), 4.5), sharey=True, squeeze=False)
    dev = sorted(set(args.dev_steps))
    colours = plt.cm.viridis(np.linspace(0, 0.9, max(1, len(dev))))
    for ax, m in zip(axes[0], motivations, strict=True):
        curves = [(f"{d // 1000}k dev. steps", results.get(f"{m}_{d}"), c) for d, c in zip(dev, colours,
                                                                                              strict=True)]
        curves.append(("No skills", results.get("flat"), "tab:red"))
        for name, r, c in curves:
            if r is None:
                continue
            y = smooth(r.steps_per_episode, args.smooth)
            mean, sem = mean_sem(y, axis=0)
            ep = np.arange(y.shape[1]) + (args.smooth if y.shape[1] < r.steps_per_episode.shape[1] else 1)
            ax.plot(ep, mean, color=c, label=name, lw=1.2)
            ax.fill_between(ep, np.maximum(mean - sem, 1), mean + sem, color=c, alpha=0.25, lw=0)
        ax.axhline(ref["mean"], color="k", ls="--", lw=1, label="optimum (controller estimate)")
        for (label, r), ls in zip(skills_references(args.skills_reference, True).items(), (":", "-.", (0, (1, 3))),
                                  strict=False):
            ax.axhline(r["estimate"], color="0.35", ls=ls, lw=1.2, label=f"skills alone, per task pair ({label})")
        ax.set_yscale("log")
        ax.set_title(m.replace("_", " "))
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel(f"steps per episode (moving average of {args.smooth})")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()

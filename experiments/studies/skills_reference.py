"""What can a task policy over the discovered skills alone reach? A second reference line for Figure 7.

The primitive-action optimum (≈ 209 steps, `imrl_jax.agents.baselines`) comes from a hand-made controller that
brakes; a policy that can only call skills cannot brake like that. This study estimates what the skill agent of
Figure 7 reaches when it has practice to spare: it runs the skill agent (the Figure 7 task config, skills from one
development snapshot, skills keep learning) on each pair of opposite tasks alone, i → j and j → i, so that after a
success the other task starts where the car stands and each task gets half of the episodes instead of a twelfth.
The six pairs hold the 12 tasks once each, so the mean over pairs of the last block weights every task equally
(`--pairs` runs a subset: then the estimate covers those pairs only). The
flat agent runs on the same pairs (`--flat`) as a check that the episode budget suffices (docs/tasks.md: flat reaches
~1.3× the optimum on one pair in 3 000 episodes).

    python experiments/studies/skills_reference.py results/development/<run>/snapshot_150000.npz \
        --seeds 0-4 --episodes 3000 --out results/skills_reference/novelty_150000 [--flat]

Writes DIR/reference.json: per pair and seed the mean steps per episode over the last `--last` episodes, their mean
over pairs per seed, the estimate (mean over seeds) with a 95 % bootstrap interval, and the same for flat.
`fig7_tasks.py --skills-reference DIR/reference.json` draws the estimate in the figure. Finished pairs are kept in
DIR/<agent>_<i>_<j>/ and reused when the command runs again.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np

from imrl_jax import files
from imrl_jax.agents.flat import FlatConfig
from imrl_jax.agents.protocol import PhaseConfig, load_task_results, task_identity
from imrl_jax.agents.skill_agent import TaskConfig
from imrl_jax.agents.skills import skills_digest
from imrl_jax.analysis.results import bootstrap_ci
from imrl_jax.config import with_overrides
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.runtime.tasks import run_flat, run_tasks_batch


def parse_range(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def task_pairs(n_valleys: int = 2) -> list[tuple[int, int]]:
    """(task i → j, task j → i) index pairs over MultiValley.tasks, each unordered valley pair once."""
    tasks = np.asarray(MultiValley(n_valleys).tasks)
    index = {(int(a), int(b)): k for k, (a, b) in enumerate(tasks)}
    return [(index[(a, b)], index[(b, a)]) for (a, b) in sorted(index) if a < b]


def last_block(res, last: int, cap: int) -> np.ndarray:
    """(seeds,) mean steps per episode over the last `last` episodes (an unfinished episode counts as the cap)."""
    spe = np.asarray(res.steps_per_episode, np.float64)
    return np.where(np.isfinite(spe), spe, cap)[:, -last:].mean(1)


def run_pair(kind, base, pair, snapshot, seeds, folder: Path, digest):
    """One pair's results, loaded where finished in `folder`, else run (resumable) and saved."""
    cfg = dataclasses.replace(base, protocol=dataclasses.replace(base.protocol, task_subset=tuple(pair)))
    if files.is_finished(folder):
        return load_task_results(folder, cfg, skills=digest, seeds=seeds)
    files.claim(folder, task_identity(cfg, seeds, digest))
    if kind == "flat":
        res = run_flat(cfg, seeds, checkpoint=folder / "checkpoint.npz")
    else:
        res = run_tasks_batch(cfg, [(snapshot, seeds, seeds)], [folder.name], checkpoint=folder / "checkpoint.npz")[0]
    res.save(folder, skills=digest)
    return res


def summarise(per_pair: dict[str, np.ndarray]) -> dict:
    per_seed = np.mean(list(per_pair.values()), axis=0)
    lo, hi = bootstrap_ci(per_seed)
    return {"estimate": float(per_seed.mean()), "ci95": [lo, hi], "per_seed": per_seed.tolist(),
            "per_pair": {k: v.tolist() for k, v in per_pair.items()}}


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("snapshot", help="a development snapshot (snapshot_<step>.npz)")
    ap.add_argument("--seeds", type=parse_range, default=parse_range("0-4"))
    ap.add_argument("--episodes", type=int, default=3_000)
    ap.add_argument("--last", type=int, default=1_000, help="episodes at the end that the estimate averages")
    ap.add_argument("--task-set", nargs="*", default=[], help="TaskConfig overrides, KEY=VALUE (dotted)")
    ap.add_argument("--flat", action="store_true", help="also run the flat agent on the same pairs")
    ap.add_argument("--pairs", type=int, nargs="+", default=None, metavar="K",
                    help="only these of the six pairs (indices into the list the script prints; default all)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if not 1 <= args.last <= args.episodes:
        ap.error(f"--last must lie in [1, --episodes = {args.episodes}], got {args.last}")
    out = Path(args.out)
    files.check_writable(out)
    tcfg = with_overrides(TaskConfig(protocol=PhaseConfig(n_episodes=args.episodes)), args.task_set)
    fcfg = FlatConfig(protocol=PhaseConfig(n_episodes=args.episodes))
    cap = tcfg.protocol.max_episode_steps
    digest = skills_digest(args.snapshot, args.seeds, tcfg)
    report = {"snapshot": str(args.snapshot), "seeds": args.seeds, "episodes": args.episodes, "last": args.last,
              "task_set": args.task_set, "pairs": task_pairs(tcfg.protocol.n_valleys)}
    print("pairs (task i -> j, task j -> i):", dict(enumerate(report["pairs"])))
    if args.pairs is not None:
        bad = [k for k in args.pairs if not 0 <= k < len(report["pairs"])]
        if bad:
            ap.error(f"--pairs must index the {len(report['pairs'])} pairs, got {bad}")
        report["pairs"] = [report["pairs"][k] for k in args.pairs]
    for kind, cfg, dig in (("skills", tcfg, digest), ("flat", fcfg, None))[: 2 if args.flat else 1]:
        per_pair = {}
        for pair in report["pairs"]:
            name = f"{kind}_{pair[0]}_{pair[1]}"
            res = run_pair(kind, cfg, pair, args.snapshot, args.seeds, out / name, dig)
            per_pair[name] = last_block(res, args.last, cap)
            print(f"{name:14s} last {args.last} episodes: {per_pair[name].mean():7.0f} steps per episode "
                  f"(seeds {np.round(per_pair[name]).astype(int).tolist()}), solved {np.mean(res.solved):.2f}")
        report[kind] = summarise(per_pair)
        r = report[kind]
        print(f"{kind}: {r['estimate']:.0f} [{r['ci95'][0]:.0f}, {r['ci95'][1]:.0f}] steps per episode over the "
              f"12 tasks, each learned in a pair alone")
    report["run"] = files.run_info()
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "reference.json", report)
    print(f"wrote {out / 'reference.json'}")
    return report


if __name__ == "__main__":
    main()

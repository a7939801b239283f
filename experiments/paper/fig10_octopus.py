"""Figure 10 (paper §4.2.3): return per episode on targets A, B, C, the skill agent (skills of the octopus
developmental period, options learning on) against the flat tanh-linear policy evolved by the (16+40)-ES; mean ±
SEM and 95 % CIs over seeds; the flat agent extended until it catches up (within 10 % of the skill agent's end) or
--flat-max episodes. Writes fig10_octopus.png, summary.json (the paper's statements beside the measured numbers)
and lanes.npz (the skill lanes' final states, which fig9_octopus.py replays greedily) to --out. An interrupted
run continues: the skill lanes and the flat learner write checkpoints to --out every 5 minutes, and finished skill
lanes (lanes.npz of the same config, lanes and snapshot) are reused.

    .venv/bin/python experiments/paper/fig10_octopus.py [--snapshot results/octopus_development/snapshot_50000.npz]
        [--seeds 0 ... 9] [--episodes 1000] [--flat-max 2000] [--max-steps 1000] [--out results/fig10_octopus]
        [--targets A B C] [--quick]

--quick: 2 seeds, target C, 6 episodes of at most 30 steps, flat 40 episodes, from the --quick developmental run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from imrl_jax import files  # noqa: E402
from imrl_jax.agents.octopus_config import OctopusTaskConfig  # noqa: E402
from imrl_jax.agents.octopus_flat import OctopusFlatConfig, run_flat  # noqa: E402
from imrl_jax.agents.octopus_skill_agent import lanes_from_snapshot  # noqa: E402
from imrl_jax.analysis import fig10  # noqa: E402
from imrl_jax.analysis.results import mean_sem  # noqa: E402

log = logging.getLogger("fig10")

PAPER = {
    "faster": "the IMRL agent learns close-to-optimal policies faster (§4.2.3, Fig. 10)",
    "variance": "the learning curves exhibit less variance across all tasks",
    "catch_up": "given sufficient time, the monolithic agent can learn policies of similar quality",
    "long_run": "these abstractions may impair performance slightly in the long run",
    "not_stated": "number of runs, axes and episode count of Fig. 10",
}


def finished_lanes(path: Path, signature: dict, template):
    """The lanes of a finished skill phase saved at `path` for this signature, else None."""
    if not path.exists():
        return None
    arrays = files.read_npz(path)
    if "signature" not in arrays or json.loads(str(arrays["signature"])) != json.loads(json.dumps(signature)):
        return None
    return files.tree_from_arrays(template, {k[5:]: v for k, v in arrays.items() if k.startswith("lane/")},
                                  name=str(path))


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--snapshot", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--targets", nargs="+", default=["A", "B", "C"])
    ap.add_argument("--episodes", type=int, default=1_000)
    ap.add_argument("--flat-max", type=int, default=2_000)
    ap.add_argument("--max-steps", type=int, default=1_000)
    ap.add_argument("--out", default=None)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.targets, args.episodes, args.flat_max, args.max_steps = args.seeds[:2], ["C"], 6, 40, 30
    snapshot = Path(args.snapshot or ("results/octopus_development_quick/snapshot_4000.npz" if args.quick
                                      else "results/octopus_development/snapshot_50000.npz"))
    out = Path(args.out or ("results/fig10_octopus_quick" if args.quick else "results/fig10_octopus"))
    files.check_writable(out)
    t0 = time.perf_counter()
    cfg = OctopusTaskConfig(n_episodes=args.episodes, max_steps=args.max_steps, targets=tuple(args.targets),
                            chunk_steps=min(2_000, args.episodes * args.max_steps))
    agent, lanes, tables, spec = lanes_from_snapshot(snapshot, args.targets, args.seeds, cfg)
    # what names this run's skill lanes: a rerun continues from its checkpoint or reuses finished lanes
    signature = {"config": cfg.to_dict(), "spec": [list(x) for x in spec], "snapshot": str(snapshot),
                 "snapshot_sha256": hashlib.sha256(snapshot.read_bytes()).hexdigest()}

    def progress(st):
        ep = np.asarray(st.episodes)
        r = np.asarray(st.returns)
        last = [r[i, max(0, e - 20):e].mean() if e else np.nan for i, e in enumerate(ep)]
        log.info("[fig10 skills] episodes %d..%d of %d; recent return %.2f (%.0f s)", ep.min(), ep.max(),
                 args.episodes, np.nanmean(last), time.perf_counter() - t0)

    out.mkdir(parents=True, exist_ok=True)
    done = finished_lanes(out / "lanes.npz", signature, lanes)
    if done is not None:
        lanes = done
        log.info("[fig10 skills] reusing the finished lanes of %s", out / "lanes.npz")
    else:
        lanes = agent.run(lanes, tables, progress, checkpoint=out / "skills_checkpoint.npz", signature=signature)
        files.write_npz(out / "lanes.npz", {**{f"lane/{k}": v for k, v in files.tree_arrays(lanes).items()},
                                            "spec_target": np.asarray([t for t, _ in spec]),
                                            "spec_seed": np.asarray([s for _, s in spec]),
                                            "signature": np.asarray(json.dumps(signature, sort_keys=True))})
    t_skill = time.perf_counter() - t0
    skill = np.asarray(lanes.returns).reshape(len(args.targets), len(args.seeds), -1)

    skill_final = fig10.smooth(skill).mean(1)[:, -fig10.FINAL:].mean(1)  # per target

    def flat_progress(g, rets):
        e = rets.shape[1]
        f = fig10.smooth(rets.reshape(len(args.targets), len(args.seeds), -1)).mean(1)[:, -fig10.FINAL:].mean(1)
        log.info("[fig10 flat] episodes %d; final-window return per target %s", e, np.round(f, 2))
        return e >= args.episodes and bool(np.all(np.abs(f - skill_final) <= 0.1 * np.abs(skill_final)))

    t1 = time.perf_counter()
    fr = run_flat(OctopusFlatConfig(n_episodes=-(-args.flat_max // 40) * 40, max_steps=args.max_steps),
                  args.targets, args.seeds, flat_progress, checkpoint=out / "flat_checkpoint.npz")
    t_flat = time.perf_counter() - t1
    flat = fr["returns"].reshape(len(args.targets), len(args.seeds), -1)

    fig, axes = plt.subplots(1, len(args.targets), figsize=(4.6 * len(args.targets), 3.4), squeeze=False)
    per_target = {}
    for k, (ax, t) in enumerate(zip(axes[0], args.targets, strict=True)):
        for x, lab, col in ((skill[k], "skills", "tab:red"), (flat[k], "flat", "tab:blue")):
            sm = fig10.smooth(x)
            m, se = mean_sem(sm)
            _, h = fig10.ci95(sm)
            ep = np.arange(1, sm.shape[1] + 1)
            ax.plot(ep, m, color=col, label=lab)
            ax.fill_between(ep, m - se, m + se, color=col, alpha=0.3)
            ax.plot(ep, m - h, color=col, lw=0.5, ls="--")
            ax.plot(ep, m + h, color=col, lw=0.5, ls="--")
        ax.set(title=f"target {t}", xlabel="episode", ylabel=f"return (moving average of {fig10.SMOOTH})")
        ax.legend(fontsize=8)
        per_target[t] = fig10.compare(skill[k], flat[k])
        per_target[t]["skill_episodes"], per_target[t]["flat_episodes"] = int(skill.shape[2]), int(flat.shape[2])
        per_target[t]["skill_reached_share"] = float(np.mean(skill[k] > 0))
    fig.suptitle(f"octopus: skill agent vs flat (mean ± SEM shaded, 95 % CI dashed, {len(args.seeds)} seeds)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "fig10_octopus.png", dpi=120)
    checks = {
        "skill_faster_on_2_of_3": sum(v["skill_faster"] for v in per_target.values()) >= min(2, len(per_target)),
        "skill_less_spread_on_all": all(v["skill_less_spread"] for v in per_target.values()),
        "flat_within_10pct_on_2_of_3": sum(v["flat_within_10pct"] for v in per_target.values())
        >= min(2, len(per_target)),
    }
    files.write_json(out / "summary.json", {
        "paper": PAPER, "measured": per_target, "checks": checks, "args": vars(args), "snapshot": str(snapshot),
        "wall_s": {"skills": t_skill, "flat": t_flat, "total": time.perf_counter() - t0},
        "note": "CPU shared with other jobs", "run": files.run_info(),
    })
    for t, v in per_target.items():
        print(f"[{t}] to 90 % of best {v['level']:.1f}: skills {v['to_90']['skill']}, flat {v['to_90']['flat']}; "
              f"spread skills {v['spread']['skill']:.2f} flat {v['spread']['flat']:.2f}; final skills "
              f"{v['final']['skill']:.2f} flat {v['final']['flat']:.2f}")
    print(f"checks {checks}; skills {t_skill:.0f} s, flat {t_flat:.0f} s; wrote {out}")
    jax.clear_caches()
    return per_target


if __name__ == "__main__":
    main()

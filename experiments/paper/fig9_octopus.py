"""Figure 9 (paper §4.2.3): the greedy skill policy reaching target C, drawn as the paper does: the arm where a skill
starts in yellow, where it ends in red. Replays every seed's C lane of fig10_octopus.py (its final top level and
ε = 0, the skills' best ES weights, or where those miss C their current children, the policies the top level was
learned with) from rest; reports per seed the steps to C and the skills used, and draws the
seed that reaches C in the fewest steps with the most distinct skills (plus a GIF of its trajectory).

Beside the greedy rollout, per seed, what the skill repertoire can reach at all (imrl_jax.analysis.skill_reach):
every sequence of up to --reach-depth skill executions from rest with the skills' best weights, and how many
graph nodes hold an arm that covers each target. A target no sequence reaches is out of any top level's reach.

    .venv/bin/python experiments/paper/fig9_octopus.py [--fig10 results/fig10_octopus] [--max-steps 200]
        [--out results/fig9_octopus] [--top-episodes 200] [--reach-depth 4] [--quick]

Paper: C in 22 steps with three skills (11 steps contract into an ∩-shape, 6 unroll the first half into an S,
5 unroll the second half into a ∪).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from imrl_jax import files  # noqa: E402
from imrl_jax.agents.octopus_config import OctopusTaskConfig  # noqa: E402
from imrl_jax.agents.octopus_skill_agent import lanes_from_snapshot  # noqa: E402
from imrl_jax.analysis import skill_reach  # noqa: E402
from imrl_jax.envs.octopus import TARGETS  # noqa: E402
from imrl_jax.envs.octopus_render import animate, draw_arm  # noqa: E402


def segments(opts: np.ndarray, new: np.ndarray, n: int) -> list[tuple[int, int, int]]:
    """(option, first step, last step) of each invocation within the first n steps (steps 0-based)."""
    out = []
    for t in range(n):
        if new[t] or not out:
            out.append([int(opts[t]), t, t])
        else:
            out[-1][2] = t
    return [tuple(s) for s in out]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fig10", default=None, help="the results folder of fig10_octopus.py")
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--out", default=None)
    ap.add_argument("--top-episodes", type=int, default=200,
                    help="episodes of top-level learning over the skills frozen at their best weights before the "
                         "rollout (0: roll out the task phase's lanes as they are)")
    ap.add_argument("--reach-depth", type=int, default=4, help="skill sequences tried from rest (0: skip)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.reach_depth < 0:
        ap.error(f"--reach-depth must be >= 0, got {args.reach_depth}")
    if args.top_episodes < 0:
        ap.error(f"--top-episodes must be >= 0, got {args.top_episodes}")
    if args.quick:
        args.top_episodes = min(args.top_episodes, 4)
    src = Path(args.fig10 or ("results/fig10_octopus_quick" if args.quick else "results/fig10_octopus"))
    out = Path(args.out or ("results/fig9_octopus_quick" if args.quick else "results/fig9_octopus"))
    files.check_writable(out)
    meta = files.read_json(src / "summary.json")
    a = meta["args"]
    cfg = OctopusTaskConfig(n_episodes=a["episodes"], max_steps=a["max_steps"],
                                          targets=tuple(a["targets"]),
                                          chunk_steps=min(2_000, a["episodes"] * a["max_steps"]))
    agent, template, tables, spec = lanes_from_snapshot(Path(meta["snapshot"]), a["targets"], a["seeds"], cfg)
    arrays = files.read_npz(src / "lanes.npz")
    lanes = files.tree_from_arrays(template, {k[5:]: v for k, v in arrays.items() if k.startswith("lane/")},
                                   name=str(src / "lanes.npz"))
    c_idx = np.asarray([i for i, (t, _) in enumerate(spec) if t == "C"])
    if not len(c_idx):
        ap.error(f"{src} holds no lane for target C")
    c_seeds = [spec[i][1] for i in c_idx]
    lanes, tables = jax.tree.map(lambda x: x[c_idx], lanes), jax.tree.map(lambda x: x[c_idx], tables)
    consolidation = None
    if args.top_episodes:
        # [D] the top level goes on learning over the skills frozen at their best ES weights (learn_skills False),
        # so that its greedy policy is learned on the skills it will execute, not on the ES's perturbed children
        cfg2 = dataclasses.replace(cfg, n_episodes=args.top_episodes, max_steps=args.max_steps, targets=("C",),
                                   learn_skills=False, chunk_steps=min(2_000, args.top_episodes * args.max_steps))
        agent, fresh, tables, _ = lanes_from_snapshot(Path(meta["snapshot"]), ["C"], c_seeds, cfg2)
        lanes = agent.run(fresh.replace(top_w=lanes.top_w, es=lanes.es), tables)
        rets, lens = np.asarray(lanes.returns), np.asarray(lanes.lengths)
        consolidation = [{"hit_share": float((r > 0).mean()), "shortest": int(n[r > 0].min()) if (r > 0).any()
                          else None} for r, n in zip(rets, lens, strict=True)]
    # the greedy policy (ε = 0) from rest in the program the lanes were learned in: the skills' best weights, then,
    # without the consolidation, the children the top level was learned with where the best weights miss C
    tries = [True] if args.top_episodes else [True, False]
    rolled = {b: agent.rollout(lanes, tables, args.max_steps, best=b) for b in tries}
    runs = []
    for i, seed in enumerate(c_seeds):
        lane, table = jax.tree.map(lambda x, i=i: x[i], lanes), jax.tree.map(lambda x, i=i: x[i], tables)
        best = next((b for b in tries if rolled[b][2][:, i].any()), tries[-1])
        states, opts, hits, new = rolled[best]
        states = jax.tree.map(lambda x, i=i: x[:, i], states)
        opts, hits, new = opts[:, i], hits[:, i], new[:, i]
        weights = "best" if best else "current"
        first = int(np.argmax(hits)) + 1 if hits.any() else None
        n = first or args.max_steps
        segs = segments(opts, new, n)
        skills = sorted({o for o, _, _ in segs if o != 0})
        repertoire = {}
        if args.reach_depth:
            r = skill_reach.reach(table, lane.es, TARGETS, depth=args.reach_depth)
            repertoire = {"depth": args.reach_depth, "executions": r["executions"], "truncated": r["truncated"],
                          "fastest": {t: r[t] for t in TARGETS},
                          "nodes_covering": skill_reach.coverage(table, TARGETS),
                          "graph_nodes": int(np.asarray(table.node_valid).sum())}
        runs.append({"seed": seed, "steps": first, "skills_used": len(skills), "segments": segs, "weights": weights,
                     "states": states, "n": n, "repertoire": repertoire,
                     "consolidation": consolidation[i] if consolidation else None})
    reached = [r for r in runs if r["steps"] is not None]
    best = min(reached or runs, key=lambda r: ((r["steps"] or 10**9) if r["skills_used"] >= 3 else 10**6
                                                 + (r["steps"] or 10**9), -r["skills_used"]))
    out.mkdir(parents=True, exist_ok=True)
    env = agent.env
    params = env.task_params("C")
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for _, s0, s1 in best["segments"]:
        for t, face in ((s0, "#f5d90a"), (s1 + 1, "#d62728")):  # the state before the first and after the last step
            st = jax.tree.map(lambda x, t=t: x[t], best["states"])
            draw_arm(ax, env, st, params, targets={"C": TARGETS["C"]}, face=face, alpha=0.55, nodes=False)
    ax.set_title(f"seed {best['seed']}: C in {best['steps']} steps, {best['skills_used']} skills "
                 f"(segments {[(o, s1 - s0 + 1) for o, s0, s1 in best['segments']]})", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig9_octopus.png", dpi=130)
    frames = jax.tree.map(lambda x: x[: best["n"] + 1], best["states"])
    animate(env, frames, out / "fig9_octopus.gif", params, targets={"C": TARGETS["C"]}, fps=5, trail=3)
    steps = [r["steps"] if r["steps"] is not None else np.inf for r in runs]
    summary = {
        "paper": "C reached in 22 steps with three skills (11 + 6 + 5 steps)",
        "per_seed": [{k: r[k] for k in ("seed", "steps", "skills_used", "segments", "weights", "repertoire",
                                        "consolidation")} for r in runs],
        "top_episodes": args.top_episodes,
        "repertoire_reaches_C": sum(bool(r["repertoire"] and r["repertoire"]["fastest"]["C"]) for r in runs),
        "median_steps": (float(np.median(steps)) if np.isfinite(np.median(steps)) else None) if steps else None,
        "seeds_reaching_C": len(reached), "seeds": len(runs),
        "any_within_30_with_3_skills": any(r["steps"] is not None and r["steps"] <= 30 and r["skills_used"] >= 3
                                           for r in runs),
        "drawn_seed": best["seed"], "max_steps": args.max_steps,
    }
    files.write_json(out / "summary.json", summary)
    for r in runs:
        print(f"seed {r['seed']}: steps {r['steps']} ({r['weights']} weights), skills {r['skills_used']}, "
              f"segments {r['segments'][:8]}" + (f"; consolidation {r['consolidation']}" if r["consolidation"] else ""))
        if r["repertoire"]:
            rep = r["repertoire"]
            print(f"    repertoire (≤ {rep['depth']} skills from rest): fastest {rep['fastest']}; nodes covering "
                  f"{ {t: v['nodes'] for t, v in rep['nodes_covering'].items()} } of {rep['graph_nodes']}")
    print(f"median steps {summary['median_steps']}; within 30 with >= 3 skills: "
          f"{summary['any_within_30_with_3_skills']}; wrote {out}")
    return summary


if __name__ == "__main__":
    main()

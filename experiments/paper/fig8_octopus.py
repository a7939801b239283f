"""Figure 8: the octopus arm with its compartments and the targets A, B, C; plus an example trajectory as a GIF.

Writes results/fig8/octopus_targets.png (the arm at rest and bent by a held action, with A, B, C),
results/fig8/octopus_bend.png (snapshots of a held bending action: the "∪ attempt" of paper §4.2.3), and
results/fig8/octopus_to_C.gif (the sequence found by experiments/studies/octopus_targets.py that reaches C, if its JSON
exists; otherwise a held action).

Usage: .venv/bin/python experiments/paper/fig8_octopus.py [--quick] [--out results/fig8]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from imrl_jax.envs.octopus import TARGETS, OctopusArm  # noqa: E402
from imrl_jax.envs.octopus_render import animate, draw_arm  # noqa: E402


def trajectory(env, params, actions):
    """States after each of the (T, 3) actions, starting with the reset state (a list of T + 1 states)."""
    step = jax.jit(env.step)
    _, s = env.reset(jax.random.PRNGKey(0), params)
    states = [s]
    for a in np.asarray(actions, np.float32):
        _, s, _, terminated, _, _ = step(jax.random.PRNGKey(0), s, a, params)
        states.append(s)
        if bool(terminated):
            break
    return states


def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short trajectories (smoke run)")
    ap.add_argument("--out", default="results/fig8")
    ap.add_argument("--targets-json", default="results/octopus_targets.json")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = OctopusArm(action_dim=3)
    params = env.developmental_params()
    labels = {k: np.asarray(v) for k, v in TARGETS.items()}
    n_bend = 5 if args.quick else 30

    # 1. the arm at rest and after a held bend, with the targets
    bend = trajectory(env, params, np.tile([0.0, 1.0, 1.0], (n_bend, 1)))
    fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
    draw_arm(ax, env, bend[0], params, targets=labels, alpha=0.35, face="#cccccc", edge="#888888")
    draw_arm(ax, env, bend[-1], params, targets=None, limits=((-5, 16), (-7, 7)))
    ax.set_title(f"octopus arm at rest (grey) and after {n_bend} steps of a = (0, 1, 1); targets A, B, C")
    fig.tight_layout()
    fig.savefig(out / "octopus_targets.png")
    plt.close(fig)

    # 2. snapshots of a held bend the other way
    snaps = trajectory(env, params, np.tile([0.0, -1.0, -1.0], (n_bend, 1)))
    fig, ax = plt.subplots(figsize=(8, 5), dpi=120)
    cmap = plt.get_cmap("autumn_r")
    idx = np.linspace(0, len(snaps) - 1, 6).astype(int)
    for i, k in enumerate(idx):
        draw_arm(ax, env, snaps[k], params, targets=labels if i == 0 else None, face=cmap(i / (len(idx) - 1)),
                 alpha=0.8, nodes=i == len(idx) - 1, limits=((-5, 16), (-7, 7)))  # fmt: skip
    ax.set_title(f"a = (0, −1, −1) held: steps {', '.join(map(str, idx))}")
    fig.tight_layout()
    fig.savefig(out / "octopus_bend.png")
    plt.close(fig)

    # 3. GIF of a trajectory reaching C
    seq = None
    if Path(args.targets_json).exists():
        seq = json.loads(Path(args.targets_json).read_text())["targets"]["C"].get("best_sequence")
    if not seq:
        seq = np.tile([-0.5, 1.0, -1.0], (n_bend, 1))
    seq = np.asarray(seq)[: (5 if args.quick else None)]
    task = env.task_params("C")
    states = trajectory(env, task, seq)
    gif = animate(env, states, out / "octopus_to_C.gif", task, targets=labels, fps=6, trail=3,
                  limits=((-5, 16), (-7, 7)))  # fmt: skip
    print(f"wrote {out / 'octopus_targets.png'}, {out / 'octopus_bend.png'}, {gif} ({len(states) - 1} steps)")


if __name__ == "__main__":
    main()

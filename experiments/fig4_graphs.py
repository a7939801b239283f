"""Figure 4 of the paper: IFIGE transition graphs of the 2D multi-valley after 20 000, 30 000 and 50 000 steps.

For now the data come from uniform random exploration (one continuing run starting at rest at the centre of
valley 0, ALGORITHMS.md §1); the developmental agent replaces this policy later. Nodes are coloured by the valley
their position lies in and embedded in 2-D with Isomap on graph shortest-path distances.

    .venv/bin/python experiments/fig4_graphs.py [--steps 20000 30000 50000] [--seed 0] [--out results/fig4]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from imrl_jax.envs.multivalley import MultiValley  # noqa: E402
from imrl_jax.envs.scaling import scale, unscale  # noqa: E402
from imrl_jax.graph.ifige import IFIGE  # noqa: E402


def random_exploration(n_steps: int, seed: int, n_valleys: int = 2):
    """Uniform random actions from rest at valley 0's centre; returns scaled (states, actions, next_states)."""
    env = MultiValley(n_valleys)
    params = env.default_params
    key = jax.random.PRNGKey(seed)
    k_reset, k_act = jax.random.split(key)
    obs, state = env.reset(k_reset, params)
    actions = jax.random.randint(k_act, (n_steps,), 0, env.n_actions)

    def step(state, a):
        obs, state, *_ = env.step(None, state, a, params)
        return state, obs

    _, next_obs = jax.jit(lambda s, a: jax.lax.scan(step, s, a))(state, actions)
    all_obs = jnp.concatenate([obs[None], next_obs])
    scaled = np.asarray(scale(all_obs, env.bounds), dtype=np.float32)
    return scaled[:-1], np.asarray(actions, np.int32), scaled[1:], env


def node_valleys(env: MultiValley, nodes_scaled: np.ndarray) -> np.ndarray:
    """Valley index of each node's position (nodes in scaled units)."""
    raw = np.asarray(unscale(nodes_scaled, env.bounds))
    return np.asarray(env.valley_index(raw[:, :2]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, nargs="+", default=[20_000, 30_000, 50_000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/fig4")
    args = ap.parse_args(argv)
    if any(s <= 0 for s in args.steps):
        ap.error("--steps must be positive")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from imrl_jax.analysis.plots import plot_transition_graph

    steps = sorted(args.steps)
    s, a, sn, env = random_exploration(steps[-1], args.seed)
    graph = IFIGE(dim=4, start_state=s[0])
    os.makedirs(args.out, exist_ok=True)
    fig, axes = plt.subplots(1, len(steps), figsize=(5 * len(steps), 5))
    axes = np.atleast_1d(axes)
    done = 0
    for ax, n in zip(axes, steps, strict=True):
        t0 = time.perf_counter()
        graph.update(s[done:n], a[done:n], sn[done:n])
        done = n
        tg = graph.transition_graph()
        labels = node_valleys(env, tg.nodes)
        plot_transition_graph(tg, labels, ax=ax, label_name="valley")
        ax.set_title(f"{n} steps: {tg.n_nodes} nodes")
        print(f"{n:>7} steps: {tg.n_nodes} nodes, {int(tg.counts.nnz)} edges ({time.perf_counter() - t0:.1f} s)")
    fig.tight_layout()
    path = os.path.join(args.out, f"fig4_graphs_seed{args.seed}.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print("wrote", path)


if __name__ == "__main__":
    main()

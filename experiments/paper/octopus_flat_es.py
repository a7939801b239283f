"""The "flat" octopus learner of Fig. 10: one tanh-linear policy over the scaled 98-D state, its 297 weights evolved
by the paper's (16+40)-ES, on the reaching task for a target (A, B or C). The paper's baseline for the skill agent:
"a monolithic agent which learns a flat global policy with the same parametrization as the skill policies"
(§4.2.3). The learner lives in `imrl_jax.agents.octopus_flat` (Fig. 10 runs it from experiments/paper/fig10_octopus.py);
this script keeps its generation-by-generation curves (best parent, mean child).

    .venv/bin/python experiments/paper/octopus_flat_es.py [--targets A B C] [--generations 40] [--max-steps 200]
        [--seeds 0 1 2] [--out results/octopus_flat_es] [--quick]

Each child is evaluated on one episode: the arm starts from the same rest state and the dynamics are deterministic,
so repeated evaluations would give the same return (the paper evaluates each skill 10 times because skills start
from varying states). Return = −0.01 per step, +100 on reaching the target (episode ends), at most --max-steps
steps (the paper: 1 000). Writes learning curves (best parent's return and mean child return against episodes) as
PNG and JSON to --out (default results/octopus_flat_es; with --quick, results/octopus_flat_es_quick), with a
progress bar per target while running (best return per seed, shortest child episode and step size sigma).
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from imrl_jax.agents import octopus_flat  # noqa: E402
from imrl_jax.analysis.results import mean_sem  # noqa: E402
from imrl_jax.envs.octopus import TARGETS, OctopusArm  # noqa: E402
from imrl_jax.files import write_json  # noqa: E402
from imrl_jax.learn import es, linear  # noqa: E402


def run_target(env, name, args, esp, n_params, ax) -> dict:
    """Evolve the flat policy for target `name` on every seed at once (vmapped); plot and return its curves."""
    params = env.task_params(name).replace(max_steps_in_episode=args.max_steps)
    # One flat batch of arms over seeds x children (the integrator batches arms; a nested vmap was ~30x slower).
    flat_eval = jax.jit(lambda th, tg: octopus_flat.episode_returns(env, th, tg, args.max_steps))

    def evaluate(x):
        th = x.reshape(-1, x.shape[-1])
        ret, n = flat_eval(th, jnp.broadcast_to(jnp.asarray(params.target, jnp.float32), (th.shape[0], 2)))
        return ret.reshape(x.shape[:2]), n.reshape(x.shape[:2])

    ask = jax.jit(jax.vmap(lambda k, st: es.ask(k, st, esp)))
    tell = jax.jit(jax.vmap(lambda x, f, st: es.tell(x, f, st, esp)))
    fold = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(0, None)))
    keys = jnp.stack([jax.random.PRNGKey(seed) for seed in args.seeds])
    states = jax.vmap(lambda k: es.init(k, jnp.zeros(n_params), esp))(keys)
    best, mean_child, lengths = [], [], []
    t0 = time.perf_counter()
    bar = tqdm(range(args.generations), desc=f"target {name}", unit="generation")
    for g in bar:
        x, states = ask(fold(keys, g), states)
        ret, n = evaluate(x)
        states = tell(x, ret, states)
        best.append(np.asarray(states.fitness[:, 0]))
        mean_child.append(np.asarray(ret.mean(axis=1)))
        lengths.append(np.asarray(n.min(axis=1)))
        bar.set_postfix_str(f"best {np.round(best[-1], 2)}, shortest {lengths[-1]}, "
                            f"sigma {np.round(np.asarray(states.sigma), 3)}")
    best, mean_child = np.stack(best, 1), np.stack(mean_child, 1)  # (seeds, generations)
    episodes = (np.arange(args.generations) + 1) * esp.lam
    for y, lab in ((best, "best parent"), (mean_child, "mean child")):
        m, se = mean_sem(y)
        ax.plot(episodes, m, label=lab)
        ax.fill_between(episodes, m - se, m + se, alpha=0.25)
    ax.set(title=f"target {name}", xlabel="episodes evaluated", ylabel="return")
    ax.legend(fontsize=8)
    reached = best[:, -1] > 0
    # the best parent's episode length, from its return: −0.01 per step, the last step +100 instead
    steps_best = np.where(reached, np.round((params.target_reward - best[:, -1]) / -params.step_reward) + 1, np.nan)
    res = {"best_return": best[:, -1].tolist(), "reached": reached.tolist(), "best_steps": steps_best.tolist(),
           "first_hit_generation": [int(np.argmax(b > 0)) + 1 if (b > 0).any() else None for b in best],
           "shortest_episode": np.stack(lengths, 1)[:, -1].tolist(), "episodes": int(episodes[-1]),
           "wall_s": time.perf_counter() - t0, "best_curve": best.tolist(), "mean_child_curve": mean_child.tolist()}
    print(f"[{name}] reached by {reached.sum()} of {len(args.seeds)} seeds after {episodes[-1]} episodes; best "
          f"policy's steps per seed {res['best_steps']}; first hit in generation {res['first_hit_generation']}",
          flush=True)
    return res


def main(argv=None):
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--targets", nargs="+", default=["A", "B", "C"], choices=sorted(TARGETS))
    ap.add_argument("--generations", type=int, default=40)
    ap.add_argument("--max-steps", type=int, default=200)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", default=None,
                    help="results folder (default results/octopus_flat_es; with --quick, ..._quick)")
    ap.add_argument("--ties-to-parents", action="store_true", help="ES selection ties to the parents (es.ESParams)")
    ap.add_argument("--quick", action="store_true", help="smoke run: target A, 3 generations, 30 steps, 1 seed")
    args = ap.parse_args(argv)
    if args.quick:
        args.targets, args.generations, args.max_steps, args.seeds = ["A"], 3, 30, [0]
    if args.generations < 1 or args.max_steps < 1 or not args.seeds:
        ap.error("--generations and --max-steps must be positive and --seeds non-empty")
    if args.out is None:
        args.out = "results/octopus_flat_es_quick" if args.quick else "results/octopus_flat_es"
    out = Path(args.out)
    env = OctopusArm()
    esp = es.ESParams(ties_to_children=not args.ties_to_parents)
    n_params = linear.n_policy_params(env.obs_dim, env.action_dim)
    print(f"flat tanh-linear policy: {n_params} weights, ({esp.mu}+{esp.lam})-ES, {args.generations} generations, "
          f"episodes of at most {args.max_steps} steps", flush=True)
    summary, t_all = {}, time.perf_counter()
    fig, axes = plt.subplots(1, len(args.targets), figsize=(4.5 * len(args.targets), 3.4), squeeze=False)
    for ax, name in zip(axes[0], args.targets, strict=True):
        summary[name] = run_target(env, name, args, esp, n_params, ax)
    fig.suptitle("octopus, flat tanh-linear policy by (16+40)-ES (mean ± SEM over seeds)", fontsize=9)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "octopus_flat_es.png", dpi=120)
    write_json(out / "summary.json", {"args": vars(args), "targets": summary,
                                      "wall_s": time.perf_counter() - t_all})
    print(f"wrote {out / 'octopus_flat_es.png'} and {out / 'summary.json'} ({time.perf_counter() - t_all:.0f} s)")
    return summary


if __name__ == "__main__":
    main()

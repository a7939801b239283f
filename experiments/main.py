"""The main job (provisional, until the developmental experiment exists).

Renders the 2D multi-valley domain to `results/main/domain.png`, runs a jitted, vmapped random-policy rollout
(developmental mode, no resets) and prints its throughput and how often the car changes valley, and draws the
visited positions coloured by valley to `results/main/rollout.png`. Takes a few seconds on a laptop CPU.
Run: `python experiments/main.py [--envs 256] [--steps 20000] [--out results/main]`.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import imrl_jax  # noqa: E402, F401  (registers the gymnasium ids)
from imrl_jax.envs.multivalley import MultiValley  # noqa: E402

RECORD_EVERY = 10  # steps between recorded positions


def make_rollout(env: MultiValley, n_envs: int, n_records: int):
    """jit(rollout)(key) -> (positions (n_records, n_envs, 2), valley changes per env (n_envs,))."""
    params = env.default_params
    vstep = jax.vmap(env.step, in_axes=(None, 0, 0, None))

    @jax.jit
    def rollout(key):
        keys = jax.random.split(key, n_envs)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

        def one_step(t, carry):
            state, valley, changes, k = carry
            actions = env.random_actions(jax.random.fold_in(k, t), (n_envs,))
            _, state, _, _, _, info = vstep(k, state, actions, params)
            changes = changes + (info["valley"] != valley)
            return state, info["valley"], changes, k

        def record(carry, r):
            state, valley, changes = carry
            k = jax.random.fold_in(key, r)
            state, valley, changes, _ = jax.lax.fori_loop(
                0, RECORD_EVERY, one_step, (state, valley, changes, k)
            )
            return (state, valley, changes), state.position

        init = (state, env.valley_index(state.position), jnp.zeros(n_envs, jnp.int32))
        (_, _, changes), positions = jax.lax.scan(record, init, jnp.arange(n_records))
        return positions, changes

    return rollout


def save(fig, path: Path) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)  # a killed run never leaves a half-written file under the final name


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=256, help="parallel environments")
    ap.add_argument("--steps", type=int, default=20_000, help="steps per environment")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("results/main"))
    args = ap.parse_args(argv)
    if args.envs < 1 or args.steps < RECORD_EVERY:
        raise ValueError(f"need --envs >= 1 and --steps >= {RECORD_EVERY}, got {args.envs}, {args.steps}")
    args.out.mkdir(parents=True, exist_ok=True)
    env = MultiValley(2)

    fig, ax = plt.subplots(figsize=(5, 5))
    env.render(ax=ax)
    ax.set_title("2D multi-valley: valley indices and floors")
    save(fig, args.out / "domain.png")

    n_records = args.steps // RECORD_EVERY
    rollout = make_rollout(env, args.envs, n_records)
    jax.block_until_ready(rollout(jax.random.PRNGKey(args.seed + 1)))  # compile
    t0 = time.perf_counter()
    positions, changes = jax.block_until_ready(rollout(jax.random.PRNGKey(args.seed)))
    seconds = time.perf_counter() - t0
    total = args.envs * n_records * RECORD_EVERY
    rate = total / seconds
    n_changes = int(np.asarray(changes).sum())
    print(
        f"random-policy rollout: {args.envs} envs x {n_records * RECORD_EVERY} steps = {total:,} env-steps "
        f"in {seconds:.2f} s: {rate:,.0f} env-steps/s (jit + vmap + lax.scan, {jax.default_backend()})"
    )
    per_change = total / n_changes if n_changes else float("inf")
    print(
        f"valley changes: {n_changes:,}, one per {per_change:,.0f} steps (ALGORITHMS.md §1 measured ~2 700)"
    )

    pos = np.asarray(positions).reshape(-1, 2)
    valley = np.asarray(env.valley_index(pos))
    share = np.bincount(valley, minlength=env.n_total_valleys) / len(valley)
    print("share of recorded steps per valley: " + ", ".join(f"{v}: {s:.3f}" for v, s in enumerate(share)))
    rng = np.random.default_rng(args.seed)
    pick = rng.choice(len(pos), size=min(len(pos), 60_000), replace=False)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    env.render(ax=ax)
    sc = ax.scatter(pos[pick, 0], pos[pick, 1], c=valley[pick], s=1, cmap="tab10", vmin=0, vmax=9, alpha=0.5)
    ax.set_title(f"visited positions, random policy ({total:,} steps)")
    handles = [
        plt.Line2D([], [], ls="", marker="o", color=sc.cmap(sc.norm(v)), label=f"valley {v}")
        for v in range(env.n_total_valleys)
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)
    save(fig, args.out / "rollout.png")
    print(f"wrote {args.out / 'domain.png'} and {args.out / 'rollout.png'}")
    return {"env_steps_per_s": rate, "valley_changes": n_changes, "valley_share": share}


if __name__ == "__main__":
    main()

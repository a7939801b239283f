"""Choose the octopus targets A, B, C (docs/octopus.md) and measure the observation bounds, with our simulator.

Procedure:
1. Roll out every constant 3-D action of a G × G × G grid over [−1, 1]³ for 100 steps, and R random sequences of
   three held random actions (segment lengths 5..40 steps), and, for the bounds, arms under a fresh uniform random
   action every step (the exploration option of paper §4.2.2).
2. For every point of a candidate grid, record the first step at which it lies inside a compartment (the task's
   hit test) for each constant action and each sequence.
3. A: reached by at least 3 constant actions within 20 steps, the one farthest from the rest strip. B: reached by
   a constant action within 100 steps but by none within 20, the one reached by most constant actions. C: reached
   by no constant action within 100 steps but by a sequence, the one reached by most sequences among those at
   least 1 away from every constant-reachable point. "No constant action" is judged on two interleaved grids
   (G = 9 and 7 per axis).
4. Bounds: per observation dimension, min and max over all rollouts widened by 5 % of the range.

Usage: .venv/bin/python experiments/studies/octopus_targets.py [--quick] [--out results/octopus_targets.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from imrl_jax.envs.octopus import OctopusArm, winding_number  # noqa: E402

_ROLLOUTS = {}


def rollout(env, params, actions, block=512):
    """actions (T, B, 3) -> node positions (T, B, 2, N+1, 2) and observations (T, B, 2 + 8N), float32.

    Runs blocks of `block` arms through one compiled scan (padding the last block) to compile once."""
    t, b, _ = actions.shape
    if (t, block) not in _ROLLOUTS:
        keys = jax.random.split(jax.random.PRNGKey(0), block)
        vstep = jax.vmap(env.step, in_axes=(0, 0, 0, None))

        def run(acts):
            _, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

            def body(s, a):
                obs, s, *_ = vstep(keys, s, a, params)
                return s, (jax.vmap(env.all_nodes)(s), obs)

            return jax.lax.scan(body, state, acts)[1]

        _ROLLOUTS[(t, block)] = jax.jit(run)
    run = _ROLLOUTS[(t, block)]
    n_blocks = -(-b // block)
    padded = np.concatenate([actions, np.zeros((t, n_blocks * block - b, 3), actions.dtype)], axis=1)
    outs = [run(jnp.asarray(padded[:, i * block : (i + 1) * block])) for i in range(n_blocks)]
    nodes = np.concatenate([np.asarray(o[0]) for o in outs], axis=1)[:, :b]
    obs = np.concatenate([np.asarray(o[1]) for o in outs], axis=1)[:, :b]
    return nodes, obs


def first_hits(nodes, points, chunk=64):
    """First step (1-based; T + 1 if never) at which each point lies inside a compartment, per arm.

    nodes (T, B, 2, N+1, 2), points (P, 2) -> (P, B) int."""
    t_max = nodes.shape[0]
    up, lo = nodes[:, :, 0], nodes[:, :, 1]
    quads = np.stack([up[..., :-1, :], up[..., 1:, :], lo[..., 1:, :], lo[..., :-1, :]], axis=-2)  # T,B,N,4,2

    @jax.jit
    def hits_for(points_chunk, quads):
        inside = jax.vmap(lambda p: jnp.any(winding_number(quads, p) != 0, axis=-1))(
            points_chunk
        )  # (p, T, B)
        t_idx = jnp.arange(1, t_max + 1)[None, :, None]
        return jnp.min(jnp.where(inside, t_idx, t_max + 1), axis=1)

    quads = jnp.asarray(quads)
    out = [
        np.asarray(hits_for(jnp.asarray(points[i : i + chunk]), quads)) for i in range(0, len(points), chunk)
    ]
    return np.concatenate(out)


def distance_to_rest_strip(points, n):
    """Distance of points (P, 2) from the rest arm [0, n] × [0, 1]."""
    dx = np.maximum(np.maximum(-points[:, 0], points[:, 0] - n), 0.0)
    dy = np.maximum(np.maximum(-points[:, 1], points[:, 1] - 1.0), 0.0)
    return np.hypot(dx, dy)


def main():
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small grids (smoke run)")
    ap.add_argument("--out", default="results/octopus_targets.json")
    args = ap.parse_args()
    g, g2, n_seq, n_rand, spacing = (3, 2, 32, 16, 1.0) if args.quick else (9, 7, 512, 512, 0.5)
    t_max = 100
    block = 64 if args.quick else 512
    env = OctopusArm(action_dim=3)
    params = env.developmental_params()
    rng = np.random.default_rng(0)
    t0 = time.time()

    # 1. rollouts
    axis = np.linspace(-1.0, 1.0, g)
    const = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    nodes_c, obs_c = rollout(env, params, np.broadcast_to(const, (t_max,) + const.shape), block)
    seq = np.empty((t_max, n_seq, 3), np.float32)
    for i in range(n_seq):
        cuts = np.cumsum(rng.integers(5, 41, size=3))
        segment = np.searchsorted(cuts, np.arange(t_max), side="right").clip(0, 2)
        seq[:, i] = rng.uniform(-1, 1, (3, 3))[segment]
    nodes_s, obs_s = rollout(env, params, seq, block)
    rand = rng.uniform(-1, 1, (t_max, n_rand, 3)).astype(np.float32)
    _, obs_r = rollout(env, params, rand, block)

    # a second, interleaved constant grid: decisions on "no constant action" use both
    axis2 = np.linspace(-1.0, 1.0, g2)
    const2 = np.stack(np.meshgrid(axis2, axis2, axis2, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    nodes_c2, obs_c2 = rollout(env, params, np.broadcast_to(const2, (t_max,) + const2.shape), block)
    print(f"rollouts: {len(const)} + {len(const2)} constant, {n_seq} sequences, {n_rand} random arms "
          f"({time.time() - t0:.0f} s)")  # fmt: skip

    # 2. first hits on a candidate grid
    xs = np.arange(-4.0, 16.0 + 1e-9, spacing)
    ys = np.arange(-6.0, 6.0 + 1e-9, spacing)
    points = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    hit_c = first_hits(nodes_c, points)  # (P, A)
    hit_c2 = first_hits(nodes_c2, points)
    hit_s = first_hits(nodes_s, points)  # (P, R)
    print(f"hit tests on {len(points)} points ({time.time() - t0:.0f} s)")

    # 3. choose A, B, C
    dist = distance_to_rest_strip(points, env.n_compartments)
    n20 = (hit_c <= 20).sum(1)
    n100 = (hit_c <= t_max).sum(1)
    any20 = n20 + (hit_c2 <= 20).sum(1)
    any100 = n100 + (hit_c2 <= t_max).sum(1)
    n_seq_hit = (hit_s <= t_max).sum(1)
    cand_a = np.flatnonzero((n20 >= 3) & (dist > 0.5))
    a = cand_a[np.argmax(dist[cand_a])]
    cand_b = np.flatnonzero((any20 == 0) & (n100 >= 1) & (dist > 0.5))
    b = cand_b[np.argmax(n100[cand_b] + 1e-3 * dist[cand_b])]
    const_pts = points[any100 >= 1]
    d_const = np.min(np.linalg.norm(points[:, None] - const_pts[None], axis=-1), axis=1)
    cand_c = np.flatnonzero((any100 == 0) & (n_seq_hit >= 1) & (d_const >= 1.0))
    if cand_c.size == 0:
        cand_c = np.flatnonzero((any100 == 0) & (n_seq_hit >= 1))
    c = cand_c[np.argmax(n_seq_hit[cand_c] + 1e-3 * d_const[cand_c])]
    hit_cf = hit_c2[[a, b, c]]
    const_f = const2
    best_seq = int(np.argmin(hit_s[c]))

    targets = {
        "A": dict(xy=points[a].tolist(), const_min_steps=int(hit_c[a].min()), const_actions_within_20=int(n20[a]),
                  best_const_action=const[int(np.argmin(hit_c[a]))].tolist()),
        "B": dict(xy=points[b].tolist(), const_min_steps=int(hit_c[b].min()), const_actions_within_100=int(n100[b]),
                  best_const_action=const[int(np.argmin(hit_c[b]))].tolist()),
        "C": dict(xy=points[c].tolist(), const_hits_within_100=int(n100[c]),
                  second_grid_const_min_steps=int(hit_cf[2].min()), sequences_reaching=int(n_seq_hit[c]),
                  of_sequences=n_seq, best_sequence_steps=int(hit_s[c, best_seq]),
                  best_sequence=seq[: int(hit_s[c, best_seq]), best_seq].round(3).tolist()),
    }  # fmt: skip
    for name, info in targets.items():
        print(name, {k: v for k, v in info.items() if k != "best_sequence"})
    print(f"second constant grid ({len(const_f)} actions): first hits A {hit_cf[0].min()}, B {hit_cf[1].min()}, "
          f"C {hit_cf[2].min()} (> {t_max} = never)")  # fmt: skip

    # 4. bounds
    allobs = np.concatenate([obs_c.reshape(-1, obs_c.shape[-1]), obs_c2.reshape(-1, obs_c2.shape[-1]),
                             obs_s.reshape(-1, obs_s.shape[-1]),
                             obs_r.reshape(-1, obs_r.shape[-1])])  # fmt: skip
    lo, hi = allobs.min(0), allobs.max(0)
    pad = 0.05 * (hi - lo)
    low, high = np.floor((lo - pad) * 10) / 10, np.ceil((hi + pad) * 10) / 10
    print("finite:", bool(np.isfinite(allobs).all()), "states:", len(allobs))
    print("theta", low[0], high[0], "omega", low[1], high[1])
    print("x range", low[2::4].min(), high[2::4].max(), "y range", low[3::4].min(), high[3::4].max())
    print("|v| max", max(-low[4::4].min(), high[4::4].max(), -low[5::4].min(), high[5::4].max()))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            dict(
                targets=targets,
                bounds_low=low.tolist(),
                bounds_high=high.tolist(),
                grid=g,
                sequences=n_seq,
                random_arms=n_rand,
                spacing=spacing,
            ),
            indent=1,
        )
    )
    print(f"wrote {out} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()

"""Uniform random exploration of the multi-valley from rest at the centre of valley 0 (the reference walk of the
OGAHC study and its acceptance test, docs/ogahc.md)."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.envs.scaling import scale


def random_walk(seeds: Sequence[int], n_steps: int, n_valleys: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """All seeds in one jitted scan: scaled states (S, T + 1, 4) and actions (S, T) int32.

    Seed k's actions are `randint(PRNGKey(seeds[k]), (n_steps,))`, so a walk depends on its length; draw the
    longest you need and slice it for shorter ones.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be positive, got {n_steps}")
    env = MultiValley(n_valleys)
    params = env.default_params
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(list(seeds)))
    actions = jax.vmap(lambda k: jax.random.randint(k, (n_steps,), 0, env.n_actions))(keys)
    pos0 = jnp.broadcast_to(env.valley_centre(0).astype(jnp.float32), (len(seeds), 2))
    vel0 = jnp.zeros((len(seeds), 2), jnp.float32)

    @jax.jit
    def run(pos, vel, acts):
        def body(carry, a):
            p, v = carry
            p, v, _ = env.physics(p, v, a, params)  # batched over seeds
            return (p, v), jnp.concatenate([p, v], axis=-1)

        _, obs = jax.lax.scan(body, (pos, vel), acts.T)
        obs = jnp.concatenate([jnp.concatenate([pos, vel], axis=-1)[None], obs])
        return jnp.swapaxes(scale(obs, env.bounds), 0, 1)

    return np.asarray(run(pos0, vel0, actions)), np.asarray(actions)

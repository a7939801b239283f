"""Eligibility traces for CMAC Q-learning: "naive" Q(λ) with replacing traces (Sutton & Barto 1998, §7.6 and §8.4).

Not in the paper, which says "Q-Learning" (§4.1.2). The first author's MMLF 1.0 learns its TD agents with traces:
the eligibility of the last (s, a) is set to 1, every stored pair moves toward Q(s, a) + δ·e, then all
eligibilities decay by λγ and those below `min_value` (default 0.1) are dropped; traces are not cut after
exploratory actions ("naive" Q(λ)). We keep that and one decision of ours [D]: where stored states share a tile
(of the same coding and action), the tile takes the eligibility of the most recent one (replacing traces per
feature, as in S&B's tile-coding examples), so a tile never moves by more than lr·δ/n_tilings per step.

The trace of one learner is a fixed-length buffer, newest first: entry k holds the active tiles, action and coding
of the pair visited k steps ago and its eligibility (λγ)^k; with (λγ)^L < min_value, L entries hold every pair
still eligible. λ = 0 gives L = 1: one-step Q-learning exactly (`cmac.update`).

Shapes: L = trace length, T = n_tilings.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from imrl_jax.learn import cmac


@struct.dataclass
class Trace:
    idx: jax.Array  # (L, T) int32 active tile per tiling of each stored pair
    action: jax.Array  # (L,) int32
    coding: jax.Array  # (L,) int32
    e: jax.Array  # (L,) float32 eligibility; 0 = empty entry
    live: jax.Array  # (L, T) bool: False where a newer entry holds the same tile of the same coding and action


def length_for(lam: float, gamma: float, min_value: float = 0.1) -> int:
    """Entries needed to hold every pair whose eligibility (λγ)^k is still ≥ min_value (1 for λ = 0, where any γ in
    [0, 1] will do)."""
    if not 0.0 <= lam <= 1.0 or not 0.0 <= gamma <= 1.0 or (lam > 0.0 and gamma == 0.0):
        raise ValueError(f"trace needs 0 <= lambda <= 1 and 0 < gamma <= 1 (0 <= gamma with lambda = 0), got "
                         f"lambda={lam}, gamma={gamma}")
    if not 0.0 < min_value <= 1.0:
        raise ValueError(f"trace min_value must lie in (0, 1], got {min_value}")
    decay = lam * gamma
    if decay <= 0.0:
        return 1
    if decay >= 1.0:
        raise ValueError(f"lambda·gamma = {decay} never decays below min_value; use lambda·gamma < 1")
    # (λγ)^k ≥ min_value for k ≤ log(min)/log(λγ); a tiny tolerance keeps an exact power on the kept side.
    return int(math.floor(math.log(min_value) / math.log(decay) + 1e-9)) + 1


def empty(length: int, n_tilings: int) -> Trace:
    """A trace with no eligible pair."""
    return Trace(idx=jnp.zeros((length, n_tilings), jnp.int32), action=jnp.zeros((length,), jnp.int32),
                 coding=jnp.zeros((length,), jnp.int32), e=jnp.zeros((length,), jnp.float32),
                 live=jnp.zeros((length, n_tilings), bool))


def clear(trace: Trace) -> Trace:
    return trace.replace(e=jnp.zeros_like(trace.e), live=jnp.zeros_like(trace.live))


def visit(trace: Trace, params: cmac.CMACParams, state: jax.Array, action, coding, decay: float,
          min_value: float) -> Trace:
    """Decay the stored eligibilities by `decay` (= λγ), drop those below `min_value`, and store (state, action)
    of `coding` as the newest pair with eligibility 1."""
    idx = cmac.tile_indices(params, state, coding)
    action = jnp.asarray(action, jnp.int32)
    coding = jnp.asarray(coding, jnp.int32)
    e = trace.e * decay
    e = jnp.where(e >= min_value, e, 0.0)
    # The new pair shadows the tiles it shares with older entries of its coding and action, for good: an entry is
    # dropped only after every older one, since eligibilities fall with age.
    same = (trace.action == action) & (trace.coding == coding)
    live = trace.live & ~((trace.idx == idx[None, :]) & same[:, None])
    return Trace(idx=jnp.concatenate([idx[None], trace.idx[:-1]]),
                 action=jnp.concatenate([action[None], trace.action[:-1]]),
                 coding=jnp.concatenate([coding[None], trace.coding[:-1]]),
                 e=jnp.concatenate([jnp.ones((1,), jnp.float32), e[:-1]]),
                 live=jnp.concatenate([jnp.ones((1, idx.shape[0]), bool), live[:-1]]))


def skill_step(trace: Trace, params: cmac.CMACParams, state: jax.Array, action, coding, new_invocation,
               running, decay: float, min_value: float) -> Trace:
    """A running skill's trace after one step: emptied when the skill was just invoked (`new_invocation`), then
    `visit`ed where `running` (a skill, not the exploration option or a primitive, acts)."""
    trace = jax.tree.map(lambda a, b: jnp.where(new_invocation, a, b), clear(trace), trace)
    visited = visit(trace, params, state, action, coding, decay, min_value)
    return jax.tree.map(lambda a, b: jnp.where(running, a, b), visited, trace)


def feature_eligibility(trace: Trace) -> jax.Array:
    """(L, T) eligibility per stored tile: e_k, or 0 where a more recent entry holds the same tile of the same
    coding and action (replacing traces per feature)."""
    return jnp.where(trace.live, trace.e[:, None], 0.0)


def update(params: cmac.CMACParams, weights: jax.Array, trace: Trace, delta: jax.Array, lr) -> jax.Array:
    """Every stored tile += lr·δ·e/n_tilings, with δ = y − Q(s, a) of the newest pair. With λ = 0 this is
    `cmac.update` toward y."""
    e = feature_eligibility(trace)
    step = jnp.asarray(lr, jnp.float32) * jnp.asarray(delta, jnp.float32) / params.n_tilings
    tilings = jnp.arange(params.n_tilings)[None, :]
    # Duplicate (coding, action, tiling, tile) entries carry 0 after `feature_eligibility`, so the adds never double.
    at = cmac.weight_index(params, trace.coding[:, None], trace.action[:, None], tilings, trace.idx)
    return weights.at[at].add(step * e)

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.learn import cmac, traces

RES = (3, 3)
T = 4


def test_length_holds_exactly_the_pairs_above_the_minimum():
    for lam, gamma, m in [(0.9, 0.99, 0.1), (0.5, 1.0, 0.25), (0.95, 0.999, 0.05), (0.3, 0.9, 0.1)]:
        decay = lam * gamma
        # plain loop: count k = 0, 1, ... with decay**k >= m
        k = 0
        while decay**k >= m - 1e-12:
            k += 1
        assert traces.length_for(lam, gamma, m) == k
    assert traces.length_for(0.0, 0.99) == 1
    assert traces.length_for(0.9, 0.99, 0.1) == 20  # (0.891)^19 = 0.111, (0.891)^20 = 0.099


@pytest.mark.parametrize("bad", [dict(lam=1.5, gamma=0.99), dict(lam=-0.1, gamma=0.99), dict(lam=1.0, gamma=1.0),
                                 dict(lam=0.9, gamma=0.99, min_value=0.0), dict(lam=0.9, gamma=0.0)])
def test_bad_trace_parameters_raise(bad):
    with pytest.raises(ValueError):
        traces.length_for(bad["lam"], bad["gamma"], bad.get("min_value", 0.1))


def test_lambda_zero_is_one_step_update():
    p = cmac.make(jax.random.key(0), RES, T, n_codings=2)
    w = jax.random.normal(jax.random.key(1), (2, 3, T, p.tiles_per_tiling))
    s = jnp.asarray([0.3, 0.8])
    tr = traces.visit(traces.empty(1, T), p, s, 2, 1, 0.0, 0.1)
    q = cmac.q_values(p, w, s, 1)[2]
    got = traces.update(p, w, tr, 5.0 - q, 0.7)
    want = cmac.update(p, w, s, 2, 5.0, 0.7, 1)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)


def reference_run(p, w0, steps, decay, min_value, lr):
    """Plain Python naive Q(λ) with replacing traces per tile: a dict (coding, action, tiling, tile) -> eligibility;
    each step sets the visited pair's tiles to 1 after decaying and pruning the others."""
    offsets = np.asarray(p.offsets, np.float64)
    res = np.asarray(p.resolutions)
    dims = tuple(n + 1 for n in p.resolutions)
    w = np.asarray(w0, np.float64).copy()
    elig = {}
    for state, action, coding, target in steps:
        elig = {k: e * decay for k, e in elig.items() if e * decay >= min_value}
        tiles = []
        for t in range(T):
            per_dim = [min(int(math.floor((state[i] + offsets[coding, t, i]) * res[i])), res[i]) for i in range(2)]
            tiles.append(int(np.ravel_multi_index(per_dim, dims)))
        q = sum(w[coding, action, t, tiles[t]] for t in range(T))
        for t in range(T):
            elig[(coding, action, t, tiles[t])] = 1.0
        delta = target - q
        for (c, a, t, i), e in elig.items():
            w[c, a, t, i] += lr * delta * e / T
    return w


@pytest.mark.parametrize("action_last", [False, True])
def test_update_matches_a_scalar_reference_with_shared_tiles(action_last):
    # Coarse tiles and small moves, so that consecutive states share tiles and the replacing rule matters.
    p = cmac.make(jax.random.key(2), RES, T, n_codings=2, action_last=action_last)
    rng = np.random.default_rng(0)
    w0 = rng.normal(size=(2, 3, T, p.tiles_per_tiling)).astype(np.float32)
    decay, min_value, lr = 0.8, 0.3, 0.6
    length = traces.length_for(0.8, 1.0, min_value)
    s = np.array([0.5, 0.5])
    steps = []
    for k in range(40):
        s = np.clip(s + rng.normal(scale=0.08, size=2), 0.0, 1.0)
        steps.append((s.copy(), int(rng.integers(3)), int(k >= 25), float(rng.normal(scale=3.0))))
    want = reference_run(p, w0, steps, decay, min_value, lr)
    w = cmac.to_action_last(w0) if action_last else jnp.asarray(w0)  # the reference indexes the default layout
    tr = traces.empty(length, T)
    for state, action, coding, target in steps:
        st = jnp.asarray(state, jnp.float32)
        tr = traces.visit(tr, p, st, action, coding, decay, min_value)
        w = traces.update(p, w, tr, target - cmac.q_values(p, w, st, coding)[action], lr)
    want = cmac.to_action_last(want) if action_last else want
    np.testing.assert_allclose(np.asarray(w), np.asarray(want), rtol=1e-4, atol=1e-4)


def test_newest_pair_takes_a_shared_tile_and_clear_empties():
    p = cmac.make(jax.random.key(3), RES, T)
    tr = traces.empty(3, T)
    s = jnp.asarray([0.41, 0.41])
    tr = traces.visit(tr, p, s, 0, 0, 0.5, 0.1)
    tr = traces.visit(tr, p, s, 0, 0, 0.5, 0.1)  # the same pair again: all its tiles shadowed
    tr = traces.visit(tr, p, s, 1, 0, 0.5, 0.1)  # another action shares no feature
    e = np.asarray(traces.feature_eligibility(tr))
    np.testing.assert_allclose(np.asarray(tr.e), [1.0, 0.5, 0.25])  # newest first
    np.testing.assert_allclose(e[0], 1.0)  # action 1
    np.testing.assert_allclose(e[1], 0.5)  # action 0, newest visit
    np.testing.assert_allclose(e[2], 0.0)  # action 0, shadowed by the newer visit of the same tiles
    assert float(jnp.sum(traces.clear(tr).e)) == 0.0

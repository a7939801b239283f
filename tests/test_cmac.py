import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.learn import cmac

RES = (7, 7, 5, 5)
T = 10


def ref_tiles(offsets, res, state):
    """Plain numpy tile indices: offsets (T, d) of one coding, state (d,)."""
    s = np.clip(np.asarray(state, np.float64), 0.0, 1.0)
    dims = tuple(n + 1 for n in res)
    out = []
    for off in np.asarray(offsets, np.float64):
        per_dim = [min(int(np.floor((s[i] + off[i]) * res[i])), res[i]) for i in range(len(res))]
        out.append(np.ravel_multi_index(per_dim, dims))
    return np.array(out)


def test_offsets_within_one_tile_width():
    p = cmac.make(jax.random.key(0), RES, T, n_codings=5)
    off = np.asarray(p.offsets)
    chex.assert_shape(off, (5, T, 4))
    assert np.all(off >= 0)
    assert np.all(off < 1.0 / np.asarray(RES)[None, None, :])
    # independent codings have different offsets
    assert not np.allclose(off[0], off[1])


def test_tile_indices_match_reference():
    p = cmac.make(jax.random.key(1), RES, T, n_codings=3)
    rng = np.random.default_rng(0)
    states = np.concatenate([rng.uniform(-0.2, 1.2, (200, 4)), np.zeros((1, 4)), np.ones((1, 4)),
                             np.full((1, 4), 1 - 1e-7)])
    assert p.tiles_per_tiling == 8 * 8 * 6 * 6
    for c in range(3):
        got = np.asarray(jax.vmap(lambda s, c=c: cmac.tile_indices(p, s, c))(jnp.asarray(states, jnp.float32)))
        want = np.stack([ref_tiles(p.offsets[c], RES, s.astype(np.float32)) for s in states])
        np.testing.assert_array_equal(got, want)
        assert got.min() >= 0 and got.max() < p.tiles_per_tiling
    # one state per call (vmap for many): a batch, or a state of the wrong dimension, is refused at trace time
    for bad in (jnp.zeros((T, 4)), jnp.zeros(1), jnp.zeros(5)):
        with pytest.raises(AssertionError):
            cmac.tile_indices(p, bad, 0)


def test_initial_q_is_init_value():
    p = cmac.make(jax.random.key(2), RES, T, n_codings=2)
    w = cmac.init_weights(p, 4, -100.0)
    chex.assert_shape(w, (2, 4, T, p.tiles_per_tiling))
    chex.assert_type(w, jnp.float32)
    q = cmac.q_values(p, w, jnp.array([0.3, 0.2, 0.9, 0.1]), 1)
    np.testing.assert_allclose(np.asarray(q), -100.0, rtol=1e-6)


@pytest.mark.parametrize("action_last", [False, True])
def test_q_after_update_sequence_matches_reference(action_last):
    n_codings, n_actions, init = 3, 4, -100.0
    p = cmac.make(jax.random.key(3), RES, T, n_codings=n_codings, action_last=action_last)
    w = cmac.init_weights(p, n_actions, init)
    ref = {}  # (c, a, t, tile) -> weight; missing = init / T

    def ref_q(c, a, s):
        tiles = ref_tiles(p.offsets[c], RES, s)
        return sum(ref.get((c, a, t, int(tiles[t])), init / T) for t in range(T))

    rng = np.random.default_rng(1)
    # states drawn near a few centres so updates interact through shared tiles
    centres = rng.random((3, 4))
    upd = jax.jit(cmac.update)
    for _ in range(60):
        s = np.clip(centres[rng.integers(3)] + rng.normal(0, 0.05, 4), 0, 1).astype(np.float32)
        c, a = int(rng.integers(n_codings)), int(rng.integers(n_actions))
        y, lr = float(rng.normal(-50, 30)), float(rng.choice([1.0, 0.5, 0.1]))
        q = ref_q(c, a, s)
        for t, tile in enumerate(ref_tiles(p.offsets[c], RES, s)):
            key = (c, a, t, int(tile))
            ref[key] = ref.get(key, init / T) + lr * (y - q) / T
        w = upd(p, w, jnp.asarray(s), a, y, lr, c)
        if lr == 1.0:
            assert float(cmac.q_values(p, w, jnp.asarray(s), c)[a]) == pytest.approx(y, abs=1e-3)
    for _ in range(30):
        s = np.clip(centres[rng.integers(3)] + rng.normal(0, 0.05, 4), 0, 1).astype(np.float32)
        for c in range(n_codings):
            got = np.asarray(cmac.q_values(p, w, jnp.asarray(s), c))
            want = np.array([ref_q(c, a, s) for a in range(n_actions)])
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)


def test_jit_and_vmap_over_seeds_agree_with_single_calls():
    keys = jax.random.split(jax.random.key(4), 3)
    states = jax.random.uniform(jax.random.key(5), (3, 4))

    def one(key, s):
        p = cmac.make(key, (5, 5, 3, 3), T, n_codings=2)
        w = cmac.init_weights(p, 32, 0.0)
        w = cmac.update(p, w, s, 7, 3.0, 1.0, 1)
        w = cmac.update(p, w, 1.0 - s, 2, -1.0, 0.5, 0)
        return jnp.stack([cmac.q_values(p, w, s, 1), cmac.q_values(p, w, 1.0 - s, 0)])

    one_jit = jax.jit(one)
    single = np.stack([np.asarray(one_jit(k, s)) for k, s in zip(keys, states, strict=True)])
    np.testing.assert_allclose(np.asarray(one(keys[0], states[0])), single[0], rtol=1e-6, atol=1e-6)
    batched = np.asarray(jax.jit(jax.vmap(one))(keys, states))
    np.testing.assert_allclose(batched, single, rtol=1e-6, atol=1e-6)
    assert single[:, 0, 7] == pytest.approx(3.0, abs=1e-5)


def test_memory_per_coding_and_bad_input():
    p = cmac.make(jax.random.key(0), RES, T)
    assert cmac.nbytes_per_coding(p, 4) == 8 * 8 * 6 * 6 * T * 4 * 4
    assert cmac.init_weights(p, 4, 0.0).nbytes == cmac.nbytes_per_coding(p, 4)
    with pytest.raises(ValueError, match="resolutions"):
        cmac.make(jax.random.key(0), (7, 0), T)
    with pytest.raises(ValueError, match="n_tilings"):
        cmac.make(jax.random.key(0), RES, 0)
    with pytest.raises(ValueError, match="n_actions"):
        cmac.init_weights(p, 0, 0.0)


@pytest.mark.parametrize("action_last", [False, True])
def test_q_values_all_and_update_all_match_single_coding_calls(action_last):
    """The all-codings forms equal a loop of single-coding calls; a coding with lr 0 is left untouched."""
    n_codings, n_actions = 5, 4
    params = cmac.make(jax.random.key(3), RES, T, n_codings=n_codings, action_last=action_last)
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=cmac.init_weights(params, n_actions, 0.0).shape).astype(np.float32))
    s = jnp.asarray(rng.random(4).astype(np.float32))
    q_all = np.asarray(cmac.q_values_all(params, w, s))
    for c in range(n_codings):
        np.testing.assert_allclose(q_all[c], np.asarray(cmac.q_values(params, w, s, c)), rtol=1e-6, atol=1e-5)
    targets = jnp.asarray(rng.normal(size=n_codings).astype(np.float32))
    lrs = jnp.asarray([1.0, 0.0, 0.5, 0.0, 0.25], jnp.float32)
    got = np.asarray(cmac.update_all(params, w, s, 2, targets, lrs))
    want = w
    for c in range(n_codings):
        if float(lrs[c]) != 0.0:
            want = cmac.update(params, want, s, 2, targets[c], lrs[c], c)
    np.testing.assert_allclose(got, np.asarray(want), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(got[1], np.asarray(w)[1])
    np.testing.assert_array_equal(got[3], np.asarray(w)[3])
    with pytest.raises(AssertionError):  # one target and one lr per coding
        cmac.update_all(params, w, s, 2, targets[:, None], lrs)
    # lr 1: Q(s, 2) of coding 0 becomes its target
    assert abs(float(cmac.q_values(params, jnp.asarray(got), s, 0)[2]) - float(targets[0])) < 1e-4


def test_the_action_last_layout_holds_the_same_values_and_learns_the_same():
    """to_action_last moves the action axis last; lookups and updates in either layout agree bit for bit, and the
    weight (c, a, t, tile) of one layout sits at [c, t, tile, a] of the other."""
    p = cmac.make(jax.random.key(6), RES, T, n_codings=3)
    p_last = cmac.make(jax.random.key(6), RES, T, n_codings=3, action_last=True)
    np.testing.assert_array_equal(np.asarray(p.offsets), np.asarray(p_last.offsets))  # same offsets
    chex.assert_shape(cmac.init_weights(p_last, 5, 0.0), (3, T, p.tiles_per_tiling, 5))
    rng = np.random.default_rng(2)
    w = jnp.asarray(rng.normal(size=(3, 5, T, p.tiles_per_tiling)).astype(np.float32))
    v = cmac.to_action_last(w)
    assert v.shape == (3, T, p.tiles_per_tiling, 5) and float(v[2, 7, 100, 4]) == float(w[2, 4, 7, 100])
    for _ in range(20):
        s = jnp.asarray(rng.random(4).astype(np.float32))
        c, a = int(rng.integers(3)), int(rng.integers(5))
        np.testing.assert_array_equal(np.asarray(cmac.q_values(p, w, s, c)), np.asarray(cmac.q_values(p_last, v, s, c)))
        y, lr = float(rng.normal(-10, 5)), float(rng.choice([1.0, 0.5]))
        w, v = cmac.update(p, w, s, a, y, lr, c), cmac.update(p_last, v, s, a, y, lr, c)
        np.testing.assert_array_equal(np.asarray(cmac.to_action_last(w)), np.asarray(v))


@pytest.mark.parametrize("action_last", [False, True])
def test_update_with_the_callers_q_equals_update_that_reads_it(action_last):
    p = cmac.make(jax.random.key(7), RES, T, n_codings=2, action_last=action_last)
    rng = np.random.default_rng(3)
    w = jnp.asarray(rng.normal(size=cmac.init_weights(p, 3, 0.0).shape).astype(np.float32))
    for _ in range(10):
        s = jnp.asarray(rng.random(4).astype(np.float32))
        c, a, y = int(rng.integers(2)), int(rng.integers(3)), float(rng.normal(-5, 2))
        q = cmac.q_values(p, w, s, c)[a]
        given, read = cmac.update(p, w, s, a, y, 0.7, c, q=q), cmac.update(p, w, s, a, y, 0.7, c)
        np.testing.assert_allclose(np.asarray(given), np.asarray(read), rtol=0, atol=1e-6)
        assert not np.array_equal(np.asarray(given), np.asarray(w))
        w = given


@pytest.mark.parametrize("action_last", [False, True])
def test_a_lanes_values_and_update_read_from_a_batch_of_lanes_equal_those_of_its_own_table(action_last):
    """`lane=`: Q and the update's (index, delta) of lane i, read from the weights of every lane, equal those of
    lane i's own table, bit for bit; one scatter of two lanes' deltas (and an out-of-range lane, dropped) equals
    updating each lane alone; the other lanes are left untouched."""
    lanes, n_actions = 4, 3
    ps = [cmac.make(jax.random.key(10 + i), RES, T, n_codings=2, action_last=action_last) for i in range(lanes)]
    rng = np.random.default_rng(4)
    w = jnp.asarray(rng.normal(size=(lanes, *cmac.init_weights(ps[0], n_actions, 0.0).shape)).astype(np.float32))
    s = jnp.asarray(rng.random((lanes, 4)).astype(np.float32))
    for i in range(lanes):
        np.testing.assert_array_equal(np.asarray(cmac.q_values(ps[i], w, s[i], 1, lane=i)),
                                      np.asarray(cmac.q_values(ps[i], w[i], s[i], 1)))
    offsets = jnp.stack([p.offsets for p in ps])
    params = cmac.CMACParams(offsets, RES, T, action_last)  # the lanes' params stacked, as a vmapped state holds them

    def at_delta(i, a, y):
        p = jax.tree.map(lambda x: x[jnp.minimum(i, lanes - 1)], params)
        return cmac.update_at(p, w, s[jnp.minimum(i, lanes - 1)], a, y, 0.5, 1, lane=i)

    idx, acts, ys = jnp.array([2, 0, lanes]), jnp.array([1, 2, 0]), jnp.array([-3.0, 4.0, 9.0], jnp.float32)
    at, delta = jax.vmap(at_delta)(idx, acts, ys)
    at = tuple(a[:, None] if a.ndim == 1 else a for a in at)
    got = np.asarray(w.at[at].add(delta[:, None], mode="drop"))
    want = np.asarray(w).copy()
    for i, a, y in [(2, 1, -3.0), (0, 2, 4.0)]:
        want[i] = np.asarray(cmac.update(ps[i], w[i], s[i], a, y, 0.5, 1))
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got[[1, 3]], np.asarray(w)[[1, 3]])

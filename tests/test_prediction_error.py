import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.motivation import base
from imrl_jax.motivation import prediction_error as pe


def brute_predict(transitions, s, k):
    if not transitions:
        return np.asarray(s, np.float64)
    starts = np.array([t[0] for t in transitions], np.float64)
    nexts = np.array([t[1] for t in transitions], np.float64)
    nn = np.argsort(((starts - s) ** 2).sum(1))[:k]
    return s + (nexts[nn] - starts[nn]).mean(0)


def dynamics(s):
    """A smooth toy option effect on [0, 1]^d."""
    return s + 0.02 * np.sin(6 * s[::-1])


def test_predict_and_reward_match_brute_force():
    model = pe.init(2, 300, 3)
    rng = np.random.default_rng(0)
    trans = []
    for _ in range(80):
        s = rng.random(3).astype(np.float32)
        s2 = dynamics(s).astype(np.float32)
        for k in (10, 4):
            want = brute_predict(trans, s, k)
            got = np.asarray(pe.predict(model, 1, jnp.asarray(s), k=k))
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        err = ((s2 - brute_predict(trans, s, 10)) ** 2).sum()
        want_r = -1 + np.tanh(1e4 * err)
        assert float(pe.reward(model, 1, jnp.asarray(s), jnp.asarray(s2))) == pytest.approx(want_r, abs=1e-4)
        model = pe.insert(model, 1, jnp.asarray(s), jnp.asarray(s2), None)
        trans.append((s, s2))
    # an empty model predicts no change
    s = jnp.array([0.2, 0.4, 0.6])
    np.testing.assert_array_equal(np.asarray(pe.predict(model, 0, s)), np.asarray(s))
    assert float(pe.reward(model, 0, s, s)) == pytest.approx(-1.0)


def test_eviction_replaces_oldest_of_k_neighbours():
    cap, k, n = 25, 10, 90
    model = pe.init(1, cap, 2)
    rng = np.random.default_rng(1)
    # reference: slots with (start, next, stamp)
    slots = []
    insert = jax.jit(lambda m, s, s2: pe.insert(m, 0, s, s2, None, k=k))
    replaced = []
    for t in range(n):
        s = rng.random(2).astype(np.float32)
        s2 = dynamics(s).astype(np.float32)
        if len(slots) < cap:
            slots.append((s, s2, t))
        else:
            starts = np.array([x[0] for x in slots], np.float32)
            d2 = ((starts - s) ** 2).sum(1)
            nn = np.argsort(d2, kind="stable")[:k]
            oldest = nn[np.argmin([slots[j][2] for j in nn])]
            replaced.append(slots[oldest][2])
            slots[oldest] = (s, s2, t)
        model = insert(model, jnp.asarray(s), jnp.asarray(s2))
        assert int(model.count[0]) == min(t + 1, cap)
    assert int(model.clock[0]) == n
    np.testing.assert_array_equal(np.asarray(model.starts[0]).T, np.array([x[0] for x in slots]))
    np.testing.assert_allclose(np.asarray(model.deltas[0]).T, np.array([x[1] - x[0] for x in slots]), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(model.stamp[0]), np.array([x[2] for x in slots]))
    # the rule is local, not first-in-first-out (FIFO would evict stamps 0, 1, 2, ... in order)
    assert replaced != list(range(len(replaced)))


def test_jit_and_vmap_over_seeds_agree():
    def run(key):
        model = pe.init(3, 15, 4)

        def body(m, k):
            ko, ks = jax.random.split(k)
            o = jax.random.randint(ko, (), 0, 3)
            s = jax.random.uniform(ks, (4,))
            s2 = s + 0.01 * jnp.cos(s)
            r = pe.reward(m, o, s, s2)
            return pe.insert(m, o, s, s2, None), r

        return jax.lax.scan(body, model, jax.random.split(key, 100))

    keys = jax.random.split(jax.random.key(3), 3)
    batched = jax.jit(jax.vmap(run))(keys)
    for i, k in enumerate(keys):
        m, r = run(k)
        np.testing.assert_allclose(np.asarray(batched[1][i]), np.asarray(r), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(batched[0].starts[i]), np.asarray(m.starts))
        np.testing.assert_array_equal(np.asarray(batched[0].stamp[i]), np.asarray(m.stamp))


def test_interface():
    mech = base.get("prediction_error")
    cfg = mech.config(capacity=30)
    model = mech.init(2, 2, cfg)
    s, s2 = jnp.array([0.5, 0.5]), jnp.array([0.51, 0.5])
    r0 = float(mech.reward(model, 1, s, s2, cfg))
    assert r0 == pytest.approx(-1 + np.tanh(1e4 * 0.01**2), abs=1e-5)
    model = mech.insert(model, 1, s, s2, jax.random.key(0), cfg)
    assert float(mech.reward(model, 1, s, s2, cfg)) == pytest.approx(-1.0, abs=1e-5)  # now predicted exactly
    model = mech.reset_option(model, 1)
    assert int(model.count[1]) == 0


def test_observe_equals_reward_then_insert():
    model = pe.init(2, 12, 3)
    rng = np.random.default_rng(5)
    for _ in range(30):
        s = jnp.asarray(rng.random(3), jnp.float32)
        s2 = s + 0.01
        r, m2 = jax.jit(pe.observe)(model, 0, s, s2)
        assert float(r) == pytest.approx(float(pe.reward(model, 0, s, s2)), abs=1e-6)
        m1 = pe.insert(model, 0, s, s2)
        for a, b in zip(jax.tree.leaves(m1), jax.tree.leaves(m2), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
        model = m2

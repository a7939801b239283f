import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.motivation import base, novelty


def brute_reward(stored, s, b, k):
    if len(stored) == 0:
        return 0.0
    d2 = ((np.asarray(stored, np.float64) - s) ** 2).sum(1)
    nearest = np.sort(d2)[:k]
    return -np.exp(-nearest / b**2).sum()


class RefMemory:
    """Plain-numpy novelty memory implementing the documented rule (float32 like the device code)."""

    def __init__(self, capacity, exact):
        self.cap, self.exact = capacity, exact
        self.x, self.nn, self.nn_idx = [], [], []
        self.dropped = self.evicted = 0

    def insert(self, s, cand):
        s = np.asarray(s, np.float32)
        d2 = [np.float32(((xi - s) ** 2).sum()) for xi in self.x]
        if len(self.x) < self.cap:
            slot, keep = len(self.x), True
        else:
            if self.exact:
                cn = [min(np.float32(((self.x[c] - xj) ** 2).sum()) for j, xj in enumerate(self.x) if j != c)
                      for c in cand]
            else:
                cn = [self.nn[c] for c in cand]
            best = int(np.argmin(cn))
            slot = int(cand[best])
            keep = min(d2) > cn[best]
        if not keep:
            self.dropped += 1
            return
        self.evicted += slot < len(self.x)
        others = [i for i in range(len(self.x)) if i != slot]
        for i in others:
            if self.nn_idx[i] == slot or d2[i] < self.nn[i]:
                self.nn[i], self.nn_idx[i] = d2[i], slot
        own = min(others, key=lambda i: d2[i]) if others else -1
        entry = (d2[own], own) if others else (np.inf, -1)
        if slot == len(self.x):
            self.x.append(s)
            self.nn.append(entry[0])
            self.nn_idx.append(entry[1])
        else:
            self.x[slot], self.nn[slot], self.nn_idx[slot] = s, entry[0], entry[1]


def test_reward_matches_brute_force_with_few_and_many_entries():
    mem = novelty.init(3, 200, 4)
    rng = np.random.default_rng(0)
    stored = []
    for i in range(60):
        s = rng.random(4).astype(np.float32) * 0.3
        for b, k in [(0.1, 10), (0.3, 3)]:
            want = brute_reward(stored, s, b, k)
            assert float(novelty.reward(mem, 2, jnp.asarray(s), b=b, k=k)) == pytest.approx(want, rel=1e-4, abs=1e-6)
        mem = novelty.insert(mem, 2, jnp.asarray(s), jax.random.key(i))
        stored.append(s)
    assert int(mem.count[2]) == 60 and int(mem.count[0]) == 0
    assert float(novelty.reward(mem, 0, jnp.zeros(4))) == 0.0  # empty memory: maximal novelty


@pytest.mark.parametrize("exact", [False, True])
def test_eviction_follows_the_rule(exact):
    cap, n = 30, 120
    mem = novelty.init(2, cap, 2)
    ref = RefMemory(cap, exact)
    rng = np.random.default_rng(1)
    insert = jax.jit(lambda m, s, k: novelty.insert(m, 1, s, k, exact=exact))
    for i in range(n):
        # clustered states so some are clearly redundant
        s = (rng.integers(4, size=2) * 0.25 + rng.normal(0, 0.03, 2)).astype(np.float32)
        key = jax.random.key(100 + i)
        cand = np.asarray(novelty.eviction_candidates(key, 25, cap))  # the candidates the device code draws
        ref.insert(s, cand)
        mem = insert(mem, jnp.asarray(s), key)
        assert int(mem.count[1]) == min(i + 1, cap)
    assert ref.dropped > 0 and ref.evicted > 0  # both branches of the rule ran
    np.testing.assert_array_equal(np.asarray(mem.states[1]).T, np.stack(ref.x))
    np.testing.assert_array_equal(np.asarray(mem.nn_idx[1]), np.array(ref.nn_idx))
    np.testing.assert_allclose(np.asarray(mem.nn_d2[1]), np.array(ref.nn), rtol=1e-6)
    assert int(mem.count[0]) == 0


def test_cache_exact_before_eviction_and_upper_bound_after():
    cap = 40
    mem = novelty.init(1, cap, 3)
    rng = np.random.default_rng(2)
    insert = jax.jit(lambda m, s, k: novelty.insert(m, 0, s, k))
    for i in range(200):
        mem = insert(mem, jnp.asarray(rng.random(3), jnp.float32), jax.random.key(i))
        x = np.asarray(mem.states[0]).T[: int(mem.count[0])].astype(np.float64)
        d = ((x[:, None] - x[None]) ** 2).sum(-1)
        np.fill_diagonal(d, np.inf)
        true_nn = d.min(1)
        cached = np.asarray(mem.nn_d2[0])[: len(x)]
        if i < cap:
            np.testing.assert_allclose(cached, true_nn, rtol=1e-5)
        else:
            assert np.all(cached >= true_nn * (1 - 1e-5))
        # the cached value is always the real distance to the stored state it names
        idx = np.asarray(mem.nn_idx[0])[: len(x)]
        if len(x) > 1:
            np.testing.assert_allclose(cached, d[np.arange(len(x)), idx], rtol=1e-5)
    assert int(mem.count[0]) == cap


def test_jit_and_vmap_over_seeds_agree():
    def run(key):
        mem = novelty.init(4, 20, 4)

        def body(m, k):
            ko, ks, ki = jax.random.split(k, 3)
            o = jax.random.randint(ko, (), 0, 4)
            s = jax.random.uniform(ks, (4,))
            r = novelty.reward(m, o, s)
            return novelty.insert(m, o, s, ki), r

        return jax.lax.scan(body, mem, jax.random.split(key, 150))

    keys = jax.random.split(jax.random.key(3), 3)
    single = [run(k) for k in keys]
    batched = jax.jit(jax.vmap(run))(keys)
    for i, (m, r) in enumerate(single):
        np.testing.assert_allclose(np.asarray(batched[1][i]), np.asarray(r), rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(batched[0].states[i]), np.asarray(m.states))
        np.testing.assert_array_equal(np.asarray(batched[0].count[i]), np.asarray(m.count))


def test_interface_registry_and_reset():
    mech = base.get("novelty")
    cfg = mech.config(capacity=50)
    mem = mech.init(3, 2, cfg)
    s, s2 = jnp.array([0.1, 0.1]), jnp.array([0.2, 0.2])
    assert float(mech.reward(mem, 1, s, s2, cfg)) == 0.0
    mem = mech.insert(mem, 1, s, s2, jax.random.key(0), cfg)
    assert float(mech.reward(mem, 1, s, s2, cfg)) == pytest.approx(-1.0, abs=1e-6)  # s' itself is stored
    mem = mech.reset_option(mem, 1)
    assert int(mem.count[1]) == 0
    with pytest.raises(ValueError, match="unknown motivation"):
        base.get("curiosity")
    with pytest.raises(ValueError, match="k=10"):
        novelty.reward(novelty.init(1, 5, 2), 0, jnp.zeros(2))


@pytest.mark.parametrize("k", [1, 2, 10])
@pytest.mark.parametrize("grid", [False, True])
def test_observe_equals_reward_then_insert(k, grid):
    # observe reads the new state's nearest neighbour off the reward's top-k (k >= 2) where insert searches all
    # slots; on a coarse grid many stored states repeat, so distances tie and the tie rule (lower slot) is tested.
    mem = novelty.init(2, 12, 3)
    rng = np.random.default_rng(5)
    observe = jax.jit(novelty.observe, static_argnames="k")
    reward = jax.jit(novelty.reward, static_argnames="k")
    insert = jax.jit(novelty.insert)
    ties = 0
    for i in range(40):
        s = jnp.asarray(rng.integers(3, size=3) * 0.5 if grid else rng.random(3), jnp.float32)
        key = jax.random.key(i)
        r, m2 = observe(mem, 1, s, key, k=k)
        assert float(r) == pytest.approx(float(reward(mem, 1, s, k=k)), rel=1e-6, abs=1e-7)
        m1 = insert(mem, 1, s, key)
        for a, b in zip(jax.tree.leaves(m1), jax.tree.leaves(m2), strict=True):
            # slots exactly; distances to float32 rounding (two compiled programs may round differently)
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
            assert np.issubdtype(np.asarray(a).dtype, np.floating) or np.array_equal(np.asarray(a), np.asarray(b))
        d2 = ((np.asarray(mem.states[1]).T[: int(mem.count[1])] - np.asarray(s)) ** 2).sum(1)
        ties += int(len(d2) > 1 and np.sort(d2)[0] == np.sort(d2)[1])
        mem = m2
    assert int(mem.count[1]) == 12  # the eviction branch ran
    assert (ties > 5) == grid


@pytest.mark.parametrize("k", [2, 3])
def test_observe_replacing_its_own_nearest_neighbour(k):
    # 1-D memory full of 0, 0.01, 0.015, 1: the pair 0.01 / 0.015 is the most redundant. A new state at 0.3 has
    # 0.015 nearest and 0.01 second; with a key whose candidates reach 0.015 first, 0.015 is evicted, and the new
    # state's cached neighbour must be 0.01 (slot 1), not the slot it replaces.
    mem = novelty.init(1, 4, 1)
    for i, x in enumerate([0.0, 0.01, 0.015, 1.0]):
        mem = novelty.insert(mem, 0, jnp.array([x]), jax.random.key(i))
    key = next(key for key in jax.random.split(jax.random.key(7), 50)
               if [c for c in np.asarray(novelty.eviction_candidates(key, 25, 4)) if c in (1, 2)][0] == 2)
    _, m2 = novelty.observe(mem, 0, jnp.array([0.3]), key, k=k)
    np.testing.assert_allclose(np.asarray(m2.states[0, 0]), [0.0, 0.01, 0.3, 1.0], rtol=1e-6)
    assert int(m2.nn_idx[0, 2]) == 1
    assert float(m2.nn_d2[0, 2]) == pytest.approx(0.29**2, rel=1e-5)
    m1 = novelty.insert(mem, 0, jnp.array([0.3]), key)
    assert int(m1.nn_idx[0, 2]) == 1


def test_capacity_one_memory():
    mem = novelty.init(1, 1, 2)
    for i in range(5):
        r, mem = novelty.observe(mem, 0, jnp.array([0.1 * i, 0.0]), jax.random.key(i), k=1)
        assert int(mem.count[0]) == 1
        # a lone stored state has no neighbour (infinite distance), so every new state is the redundant one
        # and the first state stays
        assert float(r) == pytest.approx(0.0 if i == 0 else -np.exp(-(i**2)), rel=1e-5)
    np.testing.assert_array_equal(np.asarray(mem.states[0, :, 0]), [0.0, 0.0])
    assert int(mem.nn_idx[0, 0]) == -1 and np.isinf(float(mem.nn_d2[0, 0]))


def test_eviction_candidates_are_uniform_over_the_slots():
    cap = 7
    c = np.asarray(jax.vmap(lambda k: novelty.eviction_candidates(k, 25, cap))(
        jax.random.split(jax.random.key(0), 2000))).ravel()
    assert c.min() >= 0 and c.max() <= cap - 1
    counts = np.bincount(c, minlength=cap)
    expected = c.size / cap
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 30.0  # 6 degrees of freedom: P(chi2 > 30) < 1e-4


def test_observe_seeds_equals_vmapped_observe_and_brute_force():
    # 3 memories of 2 options, capacity 600 (blocks of 256: the last one clamped), filled to 0, a count inside the
    # second block, and past capacity (evictions); 60 steps with random options.
    n, cap, dim = 3, 600, 5
    rng = np.random.default_rng(3)
    mem = jax.vmap(lambda _: novelty.init(2, cap, dim))(jnp.arange(n))
    fill = jax.jit(jax.vmap(lambda m, o, s, k: novelty.insert(m, o, s, k)))
    for i in range(cap + 40):
        s = jnp.asarray(rng.random((n, dim)), jnp.float32)
        active = np.array([False, i < 300, True])
        m2 = fill(mem, jnp.zeros(n, jnp.int32), s, jax.random.split(jax.random.key(i), n))
        mem = jax.tree.map(lambda a, b, on=active: jnp.where(on.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), m2, mem)
    assert [int(c) for c in mem.count[:, 0]] == [0, 300, cap]
    batched = jax.jit(lambda m, o, s, k: novelty.observe_seeds(m, o, s, k, b=0.3, k=10))
    vmapped = jax.jit(jax.vmap(lambda m, o, s, k: novelty.observe(m, o, s, k, b=0.3, k=10)))
    for t in range(60):
        opt = jnp.asarray(rng.integers(0, 2, n) * (t % 3 != 0), jnp.int32)
        s = jnp.asarray(rng.random((n, dim)), jnp.float32)
        keys = jax.random.split(jax.random.key(1000 + t), n)
        r1, m1 = batched(mem, opt, s, keys)
        r2, m2 = vmapped(mem, opt, s, keys)
        for j in range(n):
            o = int(opt[j])
            stored = np.asarray(mem.states[j, o]).T[: int(mem.count[j, o])]
            assert float(r1[j]) == pytest.approx(brute_reward(stored, np.asarray(s[j]), 0.3, 10), rel=1e-4, abs=1e-6)
        np.testing.assert_allclose(np.asarray(r1), np.asarray(r2), rtol=1e-6, atol=1e-7)
        for a, b in zip(jax.tree.leaves(m1), jax.tree.leaves(m2), strict=True):
            if np.issubdtype(np.asarray(a).dtype, np.floating):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
            else:
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        mem = m1
    assert int(mem.count[2, 0]) == cap

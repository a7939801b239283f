import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.learn import qlearning as ql

GAMMA = 0.99


def py_smdp(rewards, next_q, mask, terminated):
    ret = sum(GAMMA**j * r for j, r in enumerate(rewards))
    if terminated:
        return ret
    avail = [q for q, m in zip(next_q, mask, strict=True) if m]
    return ret + GAMMA ** len(rewards) * (max(avail) if avail else 0.0)


def test_one_step_target():
    q = jnp.array([1.0, 5.0, -2.0])
    assert float(ql.one_step_target(-1.0, q, False, GAMMA)) == pytest.approx(-1 + GAMMA * 5.0)
    assert float(ql.one_step_target(-1000.0, q, True, GAMMA)) == pytest.approx(-1000.0)
    mask = jnp.array([True, False, True])
    assert float(ql.one_step_target(-1.0, q, False, GAMMA, mask)) == pytest.approx(-1 + GAMMA * 1.0)


CASES = [
    ([-1.0], [0.0, 3.0, 2.0], [True, True, True], False),
    ([0.5, -0.2, 1.0], [4.0, 9.0, -1.0], [True, False, True], False),
    ([-1.0] * 7 + [-1000.0], [1.0, 2.0, 3.0], [True, True, True], True),
    ([2.0, 2.0], [1.0, 2.0, 3.0], [False, False, False], False),
]


@pytest.mark.parametrize("rewards,next_q,mask,terminated", CASES)
def test_smdp_incremental_and_closed_forms_match_reference(rewards, next_q, mask, terminated):
    want = py_smdp(rewards, next_q, mask, terminated)

    def body(acc, r):
        return ql.smdp_accumulate(acc, r, GAMMA), None

    acc, _ = jax.lax.scan(body, ql.smdp_start(), jnp.asarray(rewards))
    assert int(acc.steps) == len(rewards)
    q, m = jnp.asarray(next_q), jnp.asarray(mask)
    assert float(ql.smdp_target(acc, q, terminated, m)) == pytest.approx(want, rel=1e-5)
    assert float(ql.smdp_target_closed(jnp.asarray(rewards), GAMMA, q, terminated, m)) == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("rewards,next_q,mask,terminated", CASES)
def test_discount_once_sums_raw_rewards_and_discounts_the_bootstrap_once(rewards, next_q, mask, terminated):
    """MMLF's target between two decisions: Σ r + γ max Q (a plain reference)."""
    avail = [q for q, m in zip(next_q, mask, strict=True) if m]
    want = sum(rewards) + (0.0 if terminated else GAMMA * (max(avail) if avail else 0.0))
    acc, _ = jax.lax.scan(lambda a, r: (ql.smdp_accumulate(a, r, GAMMA, discount_once=True), None),
                          ql.smdp_start(), jnp.asarray(rewards))
    assert int(acc.steps) == len(rewards)
    got = float(ql.smdp_target(acc, jnp.asarray(next_q), terminated, jnp.asarray(mask)))
    assert got == pytest.approx(want, rel=1e-5)
    if len(rewards) > 1 and not terminated:  # the two readings differ once an option runs for several steps
        assert got != pytest.approx(py_smdp(rewards, next_q, mask, terminated), rel=1e-5)


def test_smdp_one_step_equals_one_step_target():
    acc = ql.smdp_accumulate(ql.smdp_start(), -1.0, GAMMA)
    q = jnp.array([3.0, -4.0])
    assert float(ql.smdp_target(acc, q, False)) == pytest.approx(float(ql.one_step_target(-1.0, q, False, GAMMA)))


def test_epsilon_greedy_respects_mask_and_breaks_ties_uniformly():
    n = 6000
    keys = jax.random.split(jax.random.key(0), n)
    q = jnp.array([5.0, 1.0, 1.0, 9.0, 1.0, 0.0])
    mask = jnp.array([False, True, True, False, True, True])  # masked entries hold the true maxima
    greedy = np.asarray(jax.jit(jax.vmap(lambda k: ql.epsilon_greedy(k, q, 0.0, mask)))(keys))
    assert set(np.unique(greedy)) <= {1, 2, 4}  # ties among available maxima only
    counts = np.bincount(greedy, minlength=6)[[1, 2, 4]]
    expected, sd = n / 3, np.sqrt(n * (1 / 3) * (2 / 3))
    assert np.all(np.abs(counts - expected) < 5 * sd)

    explore = np.asarray(jax.jit(jax.vmap(lambda k: ql.epsilon_greedy(k, q, 1.0, mask)))(keys))
    assert mask[explore].all()
    counts = np.bincount(explore, minlength=6)[[1, 2, 4, 5]]
    expected, sd = n / 4, np.sqrt(n * 0.25 * 0.75)
    assert np.all(np.abs(counts - expected) < 5 * sd)


def test_epsilon_rate():
    n = 20000
    keys = jax.random.split(jax.random.key(1), n)
    q = jnp.array([0.0, 10.0, 0.0, 0.0])
    a = np.asarray(jax.jit(jax.vmap(lambda k: ql.epsilon_greedy(k, q, 0.2)))(keys))
    # non-greedy picks happen with probability ε·3/4
    p = 0.2 * 0.75
    assert abs(np.mean(a != 1) - p) < 5 * np.sqrt(p * (1 - p) / n)


def test_empty_mask_gives_zero_bootstrap_and_index_zero():
    q = jnp.array([3.0, 4.0])
    none = jnp.array([False, False])
    assert float(ql.max_available(q, none)) == 0.0
    assert int(ql.epsilon_greedy(jax.random.key(0), q, 0.0, none)) == 0


def test_jit_and_vmap_agree():
    keys = jax.random.split(jax.random.key(2), 12)
    q = jax.random.normal(jax.random.key(3), (12, 5))
    mask = jax.random.uniform(jax.random.key(4), (12, 5)) < 0.6
    single = np.array([int(ql.epsilon_greedy(k, qq, 0.3, m)) for k, qq, m in zip(keys, q, mask, strict=True)])
    batched = np.asarray(jax.jit(jax.vmap(lambda k, qq, m: ql.epsilon_greedy(k, qq, 0.3, m)))(keys, q, mask))
    np.testing.assert_array_equal(single, batched)
    r = jnp.linspace(-1, 1, 12)
    t1 = np.array([float(ql.one_step_target(a, b, False, GAMMA, m)) for a, b, m in zip(r, q, mask, strict=True)])
    t2 = np.asarray(jax.jit(jax.vmap(lambda a, b, m: ql.one_step_target(a, b, False, GAMMA, m)))(r, q, mask))
    np.testing.assert_allclose(t1, t2, rtol=1e-6)


def test_epsilon_greedy_from_given_variates_matches_a_plain_reference():
    """epsilon_greedy_u(u, q, ε, mask): u[0] < ε explores (the available entry with the largest u[1:]), otherwise
    the available maximum of q, ties going to the tie with the largest u[1:]; uniform_int maps [0, 1) onto {0..n-1}."""
    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        q = rng.integers(-2, 2, n).astype(np.float32)  # many ties
        mask = rng.random(n) < 0.7
        u = rng.random(n + 1).astype(np.float32)
        eps = float(rng.choice([0.0, 0.3, 1.0]))
        got = int(ql.epsilon_greedy_u(jnp.asarray(u), jnp.asarray(q), eps, jnp.asarray(mask)))
        if not mask.any():
            want = 0
        elif u[0] < eps:
            want = max((i for i in range(n) if mask[i]), key=lambda i: u[1 + i])
        else:
            best = max(q[i] for i in range(n) if mask[i])
            want = max((i for i in range(n) if mask[i] and q[i] == best), key=lambda i: u[1 + i])
        assert got == want
    for n in (1, 4, 2500):
        us = jnp.asarray([0.0, 0.5, np.nextafter(np.float32(1), np.float32(0))], jnp.float32)
        got = [int(ql.uniform_int(x, n)) for x in us]
        assert got == [0, n // 2, n - 1]


def test_epsilon_greedy_u_refuses_variates_of_the_wrong_length():
    """u must be (n + 1,): a (2,) u would broadcast one tie-breaker over all choices instead of failing."""
    q = jnp.zeros(4)
    for u in (jnp.zeros(2), jnp.zeros(4), jnp.zeros(6)):
        with pytest.raises(AssertionError):
            ql.epsilon_greedy_u(u, q, 0.1)
    with pytest.raises(AssertionError):
        ql.epsilon_greedy_u(jnp.zeros(5), q, 0.1, jnp.ones(1, bool))  # a mask per choice

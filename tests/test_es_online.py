"""The online (16+40)-ES against a direct es.init/ask/tell sequence; masking and batching."""

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax.learn import es, es_online


def _direct(key, x0, params, returns):
    """The same ES run with direct calls: returns (G, λ, n_evals) pseudo-returns, child-major."""
    ask = jax.jit(lambda k, s: es.ask(k, s, params))
    tell = jax.jit(lambda x, f, s: es.tell(x, f, s, params))
    k_init, k_ask, k_run = jax.random.split(key, 3)
    s = es.init(k_init, x0, params)
    x, s = ask(k_ask, s)
    for g in range(returns.shape[0]):
        fit = returns[g].astype(np.float32).sum(axis=1) / returns.shape[2]  # summed in order, then the mean
        s = tell(x, jnp.asarray(fit), s)
        k_run, k_ask = jax.random.split(k_run)
        x, s = ask(k_ask, s)
    return s, x


def test_online_es_equals_direct_ask_tell():
    params = es.ESParams(mu=4, lam=6)
    n_evals, gens = 2, 4
    rng = np.random.default_rng(0)
    # pseudo-returns are integers (−1 per step, −100 on failure): sums are exact in float32
    returns = rng.choice([-1, -4, -10, -103, -105], size=(gens, params.lam, n_evals)).astype(np.float32)
    key = jax.random.PRNGKey(3)
    want, want_x = _direct(key, jnp.zeros(7), params, returns)
    st = es_online.init(key, jnp.zeros(7), params)
    stp = jax.jit(lambda s, r, a: es_online.step(s, r, params, a, n_evals))
    seen = []
    for g in range(gens):
        for i in range(params.lam):
            for j in range(n_evals):
                seen.append(np.asarray(es_online.current(st)))
                st = stp(st, returns[g, i, j], True)
                st = stp(st, 999.0, False)  # an inactive record changes nothing
    # jit fuses parent + σ·noise differently from the eager reference: the weights agree to float32 rounding
    np.testing.assert_allclose(np.asarray(st.es.parents), np.asarray(want.parents), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(st.es.fitness), np.asarray(want.fitness))
    np.testing.assert_allclose(np.asarray(st.children), np.asarray(want_x), rtol=1e-6, atol=1e-6)
    assert float(st.es.sigma) == float(want.sigma)
    assert int(st.generation) == gens and int(st.evaluations) == gens * params.lam * n_evals
    assert int(st.child) == 0 and int(st.count) == 0
    # each child is executed n_evals times in a row, in order
    assert np.array_equal(seen[0], seen[n_evals - 1]) and not np.array_equal(seen[0], seen[n_evals])
    np.testing.assert_allclose(np.asarray(es_online.best(st)), np.asarray(want.parents[0]), rtol=1e-6, atol=1e-6)


def test_batched_record_and_advance_equal_single_options():
    params = es.ESParams(mu=2, lam=3)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    batch = jax.vmap(lambda k: es_online.init(k, jnp.zeros(5), params))(keys)
    singles = [es_online.init(k, jnp.zeros(5), params) for k in keys]
    rng = np.random.default_rng(1)
    rec = jax.jit(jax.vmap(lambda s, r, a: es_online.record(s, r, a, 2)))
    adv = jax.jit(jax.vmap(lambda s: es_online.advance_where(s, params, 2)))
    one = jax.jit(lambda s, r, a: es_online.step(s, r, params, a, 2))
    for _ in range(30):
        r = rng.integers(-20, 0, size=4).astype(np.float32)
        a = rng.random(4) < 0.6
        batch = rec(batch, jnp.asarray(r), jnp.asarray(a))
        if bool(jnp.any(jax.vmap(es_online.due)(batch))):
            batch = adv(batch)
        singles = [one(s, r[i], bool(a[i])) for i, s in enumerate(singles)]
    for i, s in enumerate(singles):
        jax.tree.map(lambda b, x, i=i: np.testing.assert_array_equal(np.asarray(b[i]), np.asarray(x)), batch, s)
    assert int(batch.generation.max()) >= 2


def test_record_waits_while_advance_is_due():
    params = es.ESParams(mu=1, lam=1)
    rec = jax.jit(lambda s, r: es_online.record(s, r, True, 1))
    st = es_online.init(jax.random.PRNGKey(0), jnp.zeros(2), params)
    st = rec(st, -5.0)
    assert bool(es_online.due(st))
    st2 = rec(st, -7.0)
    assert float(st2.fitness_sum[0]) == -5.0 and int(st2.evaluations) == 1
    st3 = jax.jit(lambda s: es_online.advance(s, params, 1))(st2)
    assert float(st3.es.fitness[0]) == -5.0 and not bool(es_online.due(st3))

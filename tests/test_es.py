"""The (μ+λ)-ES against a plain-numpy generation, and as an optimiser."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax.learn import es


def numpy_tell(parents, fit, sigma, x, f, mu, lam, up=1.5, down=0.666, rate=0.2, first=False, to_children=True):
    """One plus-selection with the 1/5 rule, written out (ties to the children or to the parents, then to the lower
    index)."""
    pool_x = np.concatenate([parents, x])
    pool_f = np.concatenate([fit, np.where(np.isnan(f), -np.inf, f)])
    is_child = np.arange(mu + lam) >= mu
    order = sorted(range(mu + lam), key=lambda i: (-pool_f[i], not is_child[i] if to_children else is_child[i], i))
    order = order[:mu]
    share = sum(is_child[i] for i in order) / lam
    if not first:
        sigma *= up if share > rate else down if share < rate else 1.0
    return pool_x[order], pool_f[order], sigma


@pytest.mark.parametrize("to_children", [True, False])
@pytest.mark.parametrize("mu,lam", [(16, 40), (3, 5), (4, 2)])
def test_tell_matches_the_numpy_generation(mu, lam, to_children):
    params = es.ESParams(mu=mu, lam=lam, ties_to_children=to_children)
    rng = np.random.default_rng(0)
    state = es.init(jax.random.PRNGKey(0), jnp.zeros(6), params)
    sigma = float(state.sigma)
    parents, fit = np.asarray(state.parents), np.asarray(state.fitness)
    tell = jax.jit(lambda x, f, s: es.tell(x, f, s, params))
    for g in range(40):
        x, state = es.ask(jax.random.PRNGKey(g + 1), state, params)
        # coarse fitness values so that ties happen, and one NaN
        f = np.round(rng.normal(size=lam) * 2 + g * 0.3).astype(np.float32)
        if g == 4:
            f[0] = np.nan
        want = numpy_tell(parents, fit, sigma, np.asarray(x), f, mu, lam, first=not np.all(np.isfinite(fit)),
                          to_children=to_children)
        state = tell(x, jnp.asarray(f), state)
        parents, fit, sigma = want
        np.testing.assert_array_equal(np.asarray(state.parents), parents)
        np.testing.assert_array_equal(np.asarray(state.fitness), fit)
        assert float(state.sigma) == pytest.approx(sigma, rel=1e-6)
    assert int(state.generation) == 40


def test_ask_mutates_uniformly_drawn_parents():
    params = es.ESParams(mu=4, lam=4000)
    state = es.init(jax.random.PRNGKey(0), jnp.zeros(3), params).replace(sigma=jnp.float32(0.01))
    x, state = es.ask(jax.random.PRNGKey(1), state, params)
    diff = np.asarray(x) - np.asarray(state.parents)[np.asarray(state.parent_of)]
    assert abs(diff.std() - 0.01) < 0.001 and abs(diff.mean()) < 0.001  # σ·N(0, I) around the drawn parent
    counts = np.bincount(np.asarray(state.parent_of), minlength=4)
    chi2 = float(((counts - 1000) ** 2 / 1000).sum())
    assert chi2 < 16.3  # 3 degrees of freedom, P < 0.001


def test_it_optimises_a_sphere_and_the_step_size_follows():
    target = jnp.linspace(-1.0, 1.0, 10)
    params = es.ESParams()

    def run(key):
        def gen(state, k):
            x, state = es.ask(k, state, params)
            state = es.tell(x, -jnp.sum((x - target) ** 2, axis=1), state, params)
            return state, (state.fitness[0], state.sigma)

        k0, k1 = jax.random.split(key)
        return jax.lax.scan(gen, es.init(k0, jnp.zeros(10), params), jax.random.split(k1, 150))

    state, (best, sigma) = jax.jit(run)(jax.random.PRNGKey(0))
    best, sigma = np.asarray(best), np.asarray(sigma)
    assert np.all(np.diff(best) >= 0)  # plus-selection never loses the best
    assert best[-1] > -1e-4 and np.allclose(np.asarray(state.best), np.asarray(target), atol=0.01)
    assert sigma[-1] < 0.01 * sigma[0]  # near the optimum the 1/5 rule shrinks σ
    # vmap over seeds gives each seed's own run
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    batched = jax.jit(jax.vmap(run))(keys)
    for i in range(3):
        alone = jax.jit(run)(keys[i])
        np.testing.assert_array_equal(np.asarray(batched[0].parents[i]), np.asarray(alone[0].parents))


def test_on_a_plateau_ties_to_children_widen_the_search():
    flat = jnp.zeros(40)  # every child as good as every parent
    for to_children, grows in ((True, True), (False, False)):
        params = es.ESParams(ties_to_children=to_children)
        st = es.init(jax.random.PRNGKey(0), jnp.zeros(5), params)
        for g in range(4):
            x, st = es.ask(jax.random.PRNGKey(g), st, params)
            st = es.tell(x, flat, st, params)
        assert (float(st.sigma) > 1.0) == grows  # 1.5^3 against 0.666^3 after the first generation


def test_bad_parameters_and_shapes_are_named():
    with pytest.raises(ValueError, match="mu and lam"):
        es.ESParams(mu=0)
    with pytest.raises(ValueError, match="sigma_init"):
        es.ESParams(sigma_init=0.0)
    with pytest.raises(ValueError, match="sigma_up > 1 > sigma_down"):
        es.ESParams(sigma_up=0.9)
    with pytest.raises(ValueError, match="success_rate"):
        es.ESParams(success_rate=1.0)
    with pytest.raises(ValueError, match="x0 must be a vector"):
        es.init(jax.random.PRNGKey(0), jnp.zeros((2, 3)))
    state = es.init(jax.random.PRNGKey(0), jnp.zeros(3))
    with pytest.raises(ValueError, match="tell needs"):
        es.tell(jnp.zeros((40, 4)), jnp.zeros(40), state)

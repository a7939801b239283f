import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imrl_jax import ops


@pytest.mark.parametrize("fn,ref", [(ops.argmin, np.argmin), (ops.argmax, np.argmax)])
def test_matches_numpy_with_ties_infs_and_nans(fn, ref):
    rng = np.random.default_rng(0)
    for trial in range(30):
        x = rng.integers(0, 6, size=(7, 33)).astype(np.float32)  # many ties
        x[rng.random(x.shape) < 0.1] = np.inf
        x[rng.random(x.shape) < 0.1] = -np.inf
        if trial % 3 == 0:
            x[rng.random(x.shape) < 0.05] = np.nan
        x[0] = np.inf  # an all-inf row
        x[1] = -np.inf
        for axis in (0, 1, -1):
            got = np.asarray(jax.jit(fn, static_argnums=1)(jnp.asarray(x), axis))
            np.testing.assert_array_equal(got, ref(x, axis=axis))  # numpy: first extreme, first NaN
    b = rng.random((5, 40)) < 0.2
    np.testing.assert_array_equal(np.asarray(ops.argmax(jnp.asarray(b), -1)), np.argmax(b, axis=-1))
    i = rng.integers(-5, 5, (4, 9))
    np.testing.assert_array_equal(np.asarray(ops.argmin(jnp.asarray(i), -1)), np.argmin(i, axis=-1))
    x = rng.integers(0, 4, (6, 7)).astype(np.float32)
    assert int(ops.argmax(jnp.asarray(x))) == int(np.argmax(x))  # axis None: index into the flattened array


def test_vmap_and_scalar_result():
    x = jnp.asarray(np.random.default_rng(1).random((6, 50)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda r: ops.argmin(r))(x)), np.argmin(np.asarray(x), axis=1))
    assert ops.argmin(x[0]).shape == () and ops.argmin(x[0]).dtype == jnp.int32


def test_sq_dist_matches_numpy_for_feature_major_points():
    rng = np.random.default_rng(3)
    pts = rng.random((4, 7, 5)).astype(np.float32)  # (d, ...) feature-major
    x = rng.random(4).astype(np.float32)
    want = ((pts - x[:, None, None]) ** 2).sum(axis=0)
    np.testing.assert_allclose(np.asarray(ops.sq_dist(jnp.asarray(pts), jnp.asarray(x))), want, rtol=1e-6)


@pytest.mark.parametrize("n", [1, 2, 3, 31, 32, 33, 64, 100])
def test_min_last_is_jnp_min_for_any_length_with_infs_and_nans(n):
    rng = np.random.default_rng(n)
    x = rng.normal(size=(6, n)).astype(np.float32)
    x[1, rng.integers(n)] = np.inf
    x[2] = np.inf
    x[3, rng.integers(n)] = np.nan
    x[4, rng.integers(n)] = -np.inf
    x[5] = np.round(x[5])  # ties
    got = np.asarray(ops.min_last(jnp.asarray(x)))
    np.testing.assert_array_equal(got, np.min(x, axis=-1))  # numpy's min propagates NaN too
    ints = rng.integers(-50, 50, size=(3, n)).astype(np.int32)
    np.testing.assert_array_equal(np.asarray(ops.min_last(jnp.asarray(ints))), ints.min(-1))


def test_min_last_refuses_an_empty_axis():
    with pytest.raises(ValueError, match="empty"):
        ops.min_last(jnp.zeros((3, 0)))

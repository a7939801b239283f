"""The agent's view of a state: scaled to [0, 1] per dimension from the domain's bounds (docs/multivalley.md)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def scale(obs, bounds: tuple[np.ndarray, np.ndarray]):
    """Map raw observations (..., d) to [0, 1] per dimension (values outside the bounds fall outside [0, 1])."""
    low, high = (jnp.asarray(b, jnp.float32) for b in bounds)
    return (jnp.asarray(obs, jnp.float32) - low) / (high - low)


def unscale(x, bounds: tuple[np.ndarray, np.ndarray]):
    """Inverse of `scale`."""
    low, high = (jnp.asarray(b, jnp.float32) for b in bounds)
    return low + jnp.asarray(x, jnp.float32) * (high - low)

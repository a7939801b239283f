import os

# Tests run with JAX on CPU (the brief); set before jax is imported anywhere.
os.environ.setdefault("JAX_PLATFORMS", "cpu")

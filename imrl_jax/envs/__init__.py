"""Domains as pure JAX step functions (one per file) and their gymnasium adapters."""

from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley

__all__ = ["EnvParams", "EnvState", "MultiValley"]

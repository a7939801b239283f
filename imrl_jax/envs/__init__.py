"""Domains as pure JAX step functions (one per file) and their gymnasium adapters."""

from imrl_jax.envs.multivalley import EnvParams, EnvState, MultiValley
from imrl_jax.envs.octopus import EnvParams as OctopusParams
from imrl_jax.envs.octopus import EnvState as OctopusState
from imrl_jax.envs.octopus import OctopusArm

__all__ = ["EnvParams", "EnvState", "MultiValley", "OctopusArm", "OctopusParams", "OctopusState"]

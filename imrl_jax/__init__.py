"""imrl-jax: incremental learning of skill collections based on intrinsic motivation (Metzen & Kirchner 2013)."""

from imrl_jax.envs.gym import register_envs as _register_envs

__version__ = "0.1.0"

_register_envs()

"""gymnasium adapters over the pure JAX domains, and their registration.

The adapters wrap the non-resetting functional step, return numpy arrays and Python scalars, validate actions on the
host (the jitted step cannot raise), and render to an RGB array.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import numpy as np
from gymnasium import spaces

from imrl_jax.envs.multivalley import MultiValley


class JaxEnvAdapter(gymnasium.Env):
    """Generic adapter: `env` follows the imrl_jax contract (`reset(key, params, ...)`, `step(key, state, a, p)`).

    Subclasses set `self.action_space`, `self.observation_space` and implement `_check_action`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, env, params, render_mode: str | None = None, reset_kwargs: dict | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.env = env
        self.params = params
        self.render_mode = render_mode
        self._reset_kwargs = dict(reset_kwargs or {})
        self._reset = jax.jit(lambda k: env.reset(k, params, **self._reset_kwargs))
        self._step = jax.jit(lambda k, s, a: env.step(k, s, a, params))
        self._state = None
        self._key = jax.random.PRNGKey(0)

    def _check_action(self, action) -> Any:  # pragma: no cover - overridden
        raise NotImplementedError

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, sub = jax.random.split(self._key)
        obs, self._state = self._reset(sub)
        return np.asarray(obs, dtype=np.float32), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = self._check_action(action)
        self._key, sub = jax.random.split(self._key)
        obs, self._state, reward, terminated, truncated, info = self._step(sub, self._state, action)
        info = {k: np.asarray(v).item() if np.asarray(v).ndim == 0 else np.asarray(v) for k, v in info.items()}
        return (
            np.asarray(obs, dtype=np.float32),
            float(reward),
            bool(terminated),
            bool(truncated),
            info,
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.env.render(self._state, self.params)


class MultiValleyGym(JaxEnvAdapter):
    """`imrl_jax/MultiValley-v0`: kwargs `n_valleys` (per axis, default 2) and `task` (-1 = developmental period,
    else an index into `env.unwrapped.env.tasks`)."""

    def __init__(self, n_valleys: int = 2, task: int = -1, render_mode: str | None = None, **kwargs):
        if kwargs:
            raise TypeError(
                f"unknown keyword argument(s) for MultiValley-v0: {sorted(kwargs)}; "
                "expected n_valleys, task, render_mode"
            )
        env = MultiValley(n_valleys)
        if not isinstance(task, int | np.integer) or not -1 <= task < env.n_tasks:
            raise ValueError(f"task must be -1 (developmental) or an int in [0, {env.n_tasks}), got {task!r}")
        self.task = int(task)
        super().__init__(env, env.default_params, render_mode, reset_kwargs={"task": self.task})
        self.action_space = spaces.Discrete(env.n_actions)
        low, high = env.bounds
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)

    def _check_action(self, action):
        a = np.asarray(action)
        if a.ndim != 0 or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"MultiValley action must be an integer scalar in 0..3, got {action!r}")
        if not 0 <= int(a) < self.env.n_actions:
            raise ValueError(f"MultiValley action must be in 0..3 (NW, NE, SW, SE), got {int(a)}")
        return np.int32(a)


def register_envs() -> None:
    """Register the gymnasium ids (called on `import imrl_jax`; idempotent)."""
    registry = gymnasium.envs.registration.registry
    if "imrl_jax/MultiValley-v0" not in registry:
        gymnasium.register(id="imrl_jax/MultiValley-v0", entry_point="imrl_jax.envs.gym:MultiValleyGym")

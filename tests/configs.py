"""Task-phase configs for the tests: keyword arguments of the protocol (`PhaseConfig`) and of the agent's config in
one call, routed to where they belong."""

import dataclasses

from imrl_jax.agents.flat import FlatConfig
from imrl_jax.agents.protocol import PhaseConfig
from imrl_jax.agents.skill_agent import TaskConfig

PHASE_FIELDS = {f.name for f in dataclasses.fields(PhaseConfig)}


def _split(kw):
    return {k: v for k, v in kw.items() if k in PHASE_FIELDS}, {k: v for k, v in kw.items() if k not in PHASE_FIELDS}


def task_config(**kw) -> TaskConfig:
    phase, rest = _split(kw)
    return TaskConfig(protocol=PhaseConfig(**phase), **rest)


def flat_config(**kw) -> FlatConfig:
    phase, rest = _split(kw)
    return FlatConfig(protocol=PhaseConfig(**phase), **rest)


def replace(config, **kw):
    """`dataclasses.replace` of a TaskConfig or FlatConfig, protocol fields included (of any other config: plain)."""
    if not hasattr(config, "protocol"):
        return dataclasses.replace(config, **kw)
    phase, rest = _split(kw)
    return dataclasses.replace(config, protocol=dataclasses.replace(config.protocol, **phase), **rest)

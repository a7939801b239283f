"""The interface every intrinsic-motivation mechanism offers the agent (paper §3.3), and a registry by name.

A mechanism maps a transition s -> s' under option o to an intrinsic reward and learns from it. The agent only
sees a few pure functions with the same shape for every mechanism:

    state = mech.init(n_options, dim, config)                  per-option memories/models (a pytree)
    r     = mech.reward(state, option, s, s_next, config)      () float32, computed before `insert`
    state = mech.insert(state, option, s, s_next, key, config)
    r, state = mech.observe(state, option, s, s_next, key, config)   reward then insert, one neighbour search
    state = mech.reset_option(state, option)                   empty one slot (a slot that gets a new skill)

Use `observe` in the hot loop: it shares the neighbour search and orders the reads before the in-place writes
(calling `reward` and `insert` separately in one jitted step can make XLA copy the memories every step).

`config` is the mechanism's own config dataclass (paper values as defaults). A new mechanism (e.g. learning
progress) adds a module and one entry to REGISTRY; the agent does not change.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from imrl_jax.motivation import novelty, prediction_error


class Mechanism(NamedTuple):
    name: str
    config: type  # default config class
    init: Callable[..., Any]
    reward: Callable[..., Any]
    insert: Callable[..., Any]
    observe: Callable[..., Any]
    reset_option: Callable[..., Any]


def _novelty_init(n_options, dim, config):
    return novelty.init(n_options, config.capacity, dim)


def _novelty_reward(memory, option, s, s_next, config):
    del s  # novelty depends on the reached state only
    return novelty.reward(memory, option, s_next, b=config.b, k=config.k)


def _novelty_insert(memory, option, s, s_next, key, config):
    del s
    return novelty.insert(memory, option, s_next, key, n_candidates=config.n_candidates, exact=config.exact)


def _novelty_observe(memory, option, s, s_next, key, config):
    del s
    return novelty.observe(memory, option, s_next, key, b=config.b, k=config.k, n_candidates=config.n_candidates,
                           exact=config.exact)


def _pe_init(n_options, dim, config):
    return prediction_error.init(n_options, config.capacity, dim)


def _pe_reward(model, option, s, s_next, config):
    return prediction_error.reward(model, option, s, s_next, sigma=config.sigma, k=config.k)


def _pe_insert(model, option, s, s_next, key, config):
    return prediction_error.insert(model, option, s, s_next, key, k=config.k)


def _pe_observe(model, option, s, s_next, key, config):
    return prediction_error.observe(model, option, s, s_next, key, sigma=config.sigma, k=config.k)


REGISTRY: dict[str, Mechanism] = {
    "novelty": Mechanism("novelty", novelty.NoveltyConfig, _novelty_init, _novelty_reward, _novelty_insert,
                         _novelty_observe, novelty.reset_option),
    "prediction_error": Mechanism("prediction_error", prediction_error.PredictionErrorConfig, _pe_init,
                                  _pe_reward, _pe_insert, _pe_observe, prediction_error.reset_option),
}


def get(name: str) -> Mechanism:
    """The mechanism registered under `name`; a clear error for an unknown name."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown motivation {name!r}; known: {sorted(REGISTRY)}") from None

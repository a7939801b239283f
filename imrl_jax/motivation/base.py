"""The interface every intrinsic-motivation mechanism offers the agent (paper §3.3), and a registry by name.

A mechanism maps a transition s -> s' under option o to an intrinsic reward and learns from it. The agent only
sees a few pure functions with the same shape for every mechanism:

    state = mech.init(n_options, dim, config)                          per-option memories/models (a pytree)
    r     = mech.reward(state, option, s, s_next, config, event=None)  () float32, computed before `insert`
    state = mech.insert(state, option, s, s_next, key, config, event=None)
    r, state = mech.observe(state, option, s, s_next, key, config, event=None)   reward then insert, one search
    state = mech.reset_option(state, option)                           empty one slot (a slot that gets a new skill)

`event` is an `Event(ended, outcome)` of the step: whether the executing option ended at it and its outcome code
(`options.RUNNING` / `SUCCESS` / `FAILURE`), or None (no option ended). Novelty and prediction error ignore it;
competence progress records the outcomes of the skills' executions from it.

Use `observe` in the hot loop: it shares the neighbour search and orders the reads before the in-place writes
(calling `reward` and `insert` separately in one jitted step can make XLA copy the memories every step).

`config` is the mechanism's own config dataclass (paper values as defaults). A new mechanism adds a module and one
entry to REGISTRY; the agent does not change.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from imrl_jax.motivation import competence_progress, novelty, prediction_error


class Event(NamedTuple):
    """What happened to the executing option at a step (a pytree: vmaps with the seeds)."""

    ended: jax.Array  # () bool, the executing option ended at this step
    outcome: jax.Array  # () int32, options.RUNNING / SUCCESS / FAILURE of the step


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


def _novelty_reward(memory, option, s, s_next, config, event=None):
    del s, event  # novelty depends on the reached state only
    return novelty.reward(memory, option, s_next, b=config.b, k=config.k)


def _novelty_insert(memory, option, s, s_next, key, config, event=None):
    del s, event
    return novelty.insert(memory, option, s_next, key, n_candidates=config.n_candidates, exact=config.exact)


def _novelty_observe(memory, option, s, s_next, key, config, event=None):
    del s, event
    return novelty.observe(memory, option, s_next, key, b=config.b, k=config.k, n_candidates=config.n_candidates,
                           exact=config.exact)


def _pe_init(n_options, dim, config):
    return prediction_error.init(n_options, config.capacity, dim)


def _pe_reward(model, option, s, s_next, config, event=None):
    del event
    return prediction_error.reward(model, option, s, s_next, sigma=config.sigma, k=config.k)


def _pe_insert(model, option, s, s_next, key, config, event=None):
    del event
    return prediction_error.insert(model, option, s, s_next, key, k=config.k)


def _pe_observe(model, option, s, s_next, key, config, event=None):
    del event
    return prediction_error.observe(model, option, s, s_next, key, sigma=config.sigma, k=config.k)


def _cp_init(n_options, dim, config):
    return competence_progress.init(n_options, config.window, config.capacity, dim)


def _cp_reward(state, option, s, s_next, config, event=None):
    del s, event  # LP is held fixed during an execution: this step's outcome counts from the next one
    return competence_progress.reward(state, option, s_next, b=config.b, k=config.k, lp_ref=config.lp_ref)


def _cp_insert(state, option, s, s_next, key, config, event=None):
    del s
    return competence_progress.insert(state, option, s_next, key, event, n_candidates=config.n_candidates,
                                      exact=config.exact)


def _cp_observe(state, option, s, s_next, key, config, event=None):
    del s
    return competence_progress.observe(state, option, s_next, key, event, b=config.b, k=config.k,
                                       lp_ref=config.lp_ref, n_candidates=config.n_candidates, exact=config.exact)


REGISTRY: dict[str, Mechanism] = {
    "novelty": Mechanism("novelty", novelty.NoveltyConfig, _novelty_init, _novelty_reward, _novelty_insert,
                         _novelty_observe, novelty.reset_option),
    "prediction_error": Mechanism("prediction_error", prediction_error.PredictionErrorConfig, _pe_init,
                                  _pe_reward, _pe_insert, _pe_observe, prediction_error.reset_option),
    "competence_progress": Mechanism("competence_progress", competence_progress.CompetenceProgressConfig, _cp_init,
                                     _cp_reward, _cp_insert, _cp_observe, competence_progress.reset_option),
}


def get(name: str) -> Mechanism:
    """The mechanism registered under `name`; a clear error for an unknown name."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown motivation {name!r}; known: {sorted(REGISTRY)}") from None

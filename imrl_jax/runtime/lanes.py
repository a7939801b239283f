"""The chunked host loop: jitted chunks of a batch of lanes, lanes leaving the batch as they finish, checkpoints.

`Chunk(agent)` is `agent.chunk_steps` steps of a batch of lanes in one jitted call: the agent's `batch_step`
scanned with the variates of `variates.scan_in_blocks`. `run_lanes` calls it until every lane has its episodes,
keeping the lanes' state in a checkpoint (npz, `imrl_jax.files`) so that an interrupted run continues where it was.
"""

from __future__ import annotations

import json
import logging
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from imrl_jax import files
from imrl_jax.config import identity_dict
from imrl_jax.runtime.variates import scan_in_blocks

log = logging.getLogger(__name__)


class Chunk:
    """`agent.chunk_steps` steps of a batch of lanes (leading axis) of `agent` (a `SkillAgent` or `FlatAgent`),
    jitted: chunk(st, consts, donate=False) -> st, consts the agent's constants (the skills; None for flat). With
    `donate` the call consumes `st`: its arrays are deleted and must not be used afterwards (faster: XLA updates the
    value tables in place, where otherwise every call copies them, ~100 MB for 10 lanes, into fresh pages)."""

    def __init__(self, agent):
        self.agent = agent
        self._jit = jax.jit(self._scan)
        self._jit_donated = jax.jit(self._scan, donate_argnums=0)

    def _scan(self, st, consts):
        a = self.agent

        def body(st, u):
            return a.batch_step(st, consts, u), None

        return scan_in_blocks(body, st, a.chunk_steps, a.n_uniforms, a.n_head)

    def __call__(self, st, consts=None, donate: bool = False):
        return (self._jit_donated if donate else self._jit)(st, consts)


_chunks: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # agent -> its Chunk (a memo, like jit's cache)


def chunk_for(agent) -> Chunk:
    """The `Chunk` of `agent`, made once per agent (so its jitted chunk compiles once per batch shape)."""
    if agent not in _chunks:
        _chunks[agent] = Chunk(agent)
    return _chunks[agent]


def lane_sharding(n_lanes: int):
    """A function that places a pytree with a leading lane axis across the local devices (a one-axis mesh "lane"),
    so the jitted chunk runs the lanes of each device on it; identity where there is one device or the lanes do not
    divide evenly over the devices. A lane's numbers do not depend on the placement (tested with two CPU devices,
    `XLA_FLAGS=--xla_force_host_platform_device_count=2`)."""
    devices = jax.local_devices()
    if len(devices) < 2 or n_lanes % len(devices):
        return lambda tree: tree
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    sharding = NamedSharding(Mesh(np.asarray(devices), ("lane",)), PartitionSpec("lane"))
    return lambda tree: jax.device_put(tree, sharding)


def _own_buffers(tree):
    """A copy of `tree` with a buffer of its own per leaf (a chunk that donates its input must not get one array
    twice, as `init` gives s and s_start, nor an array the caller still holds)."""
    return jax.tree.map(jnp.copy, tree)


def _take(tree, idx: np.ndarray):
    return jax.tree.map(lambda x: x[jnp.asarray(idx)], tree)


def _put(tree, idx: np.ndarray, part):
    return jax.tree.map(lambda x, y: x.at[jnp.asarray(idx)].set(y), tree, part)


def run_lanes(
    chunk_fn: Callable, carry, consts, n_episodes: int, chunk_steps: int, cap: int, progress: bool, label: str,
    checkpoint: str | Path | None = None, signature: dict[str, Any] | None = None, checkpoint_every_s: float = 300.0,
):
    """Host loop shared by both agents: call the jitted chunk until every lane has `n_episodes` episodes (or the
    step cap). chunk_fn(carry, consts) -> carry, both with a leading lane axis (consts may be None);
    carry.record is the lanes' EpisodeRecord. Returns (carry, total_steps, timings); total_steps is what the
    longest-running lane ran. chunk_fn may donate its carry (`Chunk(...)(..., donate=True)`): each call gets buffers
    that nothing else holds, and the carry passed in stays valid.

    A lane that has its episodes leaves the batch: the next chunks run only the lanes still going (one compile per
    new batch size). A lane's numbers do not depend on the batch it runs in (tested), so this only saves the steps
    that finished lanes would have run; timings["lane_steps"] counts the steps actually run.

    With `checkpoint` (a file path) the lanes' whole state is written there at most every `checkpoint_every_s`
    seconds, and a call that finds the file continues from it (the chunks are deterministic, so the result equals
    an uninterrupted run's); `signature` (a JSON-like dict naming the run) must then match the one saved, and the
    file is deleted when the run finishes. Another run's file there raises `files.FileFormatError`."""
    t0 = time.perf_counter()
    timings = {"compile_s": 0.0, "run_s": 0.0, "lane_steps": 0, "lane_steps_run": 0}
    steps = 0
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if ckpt is not None and ckpt.exists():
        state, carry = files.read_checkpoint(ckpt, signature, template=carry)
        carry = jax.tree.map(jnp.asarray, carry)
        steps, timings = int(state["steps"]), {**timings, **state["timings"]}
        if progress:
            log.info("[%s] resumed from %s at step %d", label, ckpt, steps)
    saved = time.perf_counter()
    before = timings.pop("total_s_before", 0.0)
    counts = np.array(jax.device_get(carry.record.count))  # a writable host copy
    n_lanes = int(counts.shape[0])
    active = np.flatnonzero(counts < n_episodes)
    sub, sub_consts = ((_own_buffers(carry), consts) if len(active) == n_lanes
                       else (_take(carry, active), _take(consts, active)))
    shard = lane_sharding(len(active))  # the lane axis over the devices (identity on one device)
    sub, sub_consts = shard(sub), shard(sub_consts)
    new_shape = True  # the first chunk of a batch size includes its compile
    while steps < cap and len(active):
        tc = time.perf_counter()
        sub = chunk_fn(sub, sub_consts)
        sub_counts = np.asarray(jax.device_get(sub.record.count))
        dt = time.perf_counter() - tc
        timings["compile_s" if new_shape else "run_s"] += dt
        steps += chunk_steps
        timings["lane_steps"] += len(active) * chunk_steps
        if not new_shape:
            timings["lane_steps_run"] += len(active) * chunk_steps
        new_shape = False
        counts[active] = sub_counts
        if progress:
            log.info("[%s] step %9d  episodes min %5d mean %7.1f of %d  lanes running %3d  (%6.1f s)", label, steps,
                     counts.min(), counts.mean(), n_episodes, len(active), time.perf_counter() - t0)
        if counts.min() >= n_episodes:
            break
        done = sub_counts >= n_episodes
        if done.any():  # finished lanes leave the batch
            carry = _put(carry, active, sub)
            active = active[~done]
            shard = lane_sharding(len(active))
            sub, sub_consts = shard(_take(carry, active)), shard(_take(consts, active))
            new_shape = True
        if ckpt is not None and time.perf_counter() - saved >= checkpoint_every_s:
            carry = _put(carry, active, sub)
            so_far = dict(timings, total_s_before=before + time.perf_counter() - t0)
            files.write_checkpoint(ckpt, signature, {"steps": steps, "timings": so_far}, tree=carry)
            saved = time.perf_counter()
    carry = sub if len(active) == n_lanes else _put(carry, active, sub)
    timings["total_s"] = before + time.perf_counter() - t0
    timings["lane_steps_per_s"] = timings["lane_steps"] / max(timings["total_s"], 1e-9)
    timings["steps_per_s_after_compile"] = (
        timings["lane_steps_run"] / timings["run_s"] if timings["run_s"] > 0 else float("nan")
    )
    if ckpt is not None and ckpt.exists():
        ckpt.unlink()
    return carry, steps, timings


def run_signature(config, **parts) -> dict[str, Any]:
    """What identifies a run for its checkpoint: the config (`identity_dict`: fields added later, at their
    default, are left out, so a checkpoint written before they existed still matches) and `parts`, as JSON data."""
    return json.loads(json.dumps({"config": identity_dict(config), **parts}, default=str, sort_keys=True))


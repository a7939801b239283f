"""Runners of the task phase: a setting's lanes vmapped in jitted chunks until each has its episodes.

`run_tasks` / `run_tasks_batch` run the skill agent over the skills of development snapshots, `run_flat` the flat
baseline; both go through `lanes.run_lanes` (lanes leave the batch as they finish, checkpoints) with
`lanes.Chunk` (the agent's `batch_step` scanned over blocks of variates drawn by number). `run_and_save` runs
settings one after another and writes each one's results folder.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from imrl_jax import files
from imrl_jax.agents.flat import FlatAgent, FlatConfig
from imrl_jax.agents.protocol import TaskResults, records_to_arrays, task_identity
from imrl_jax.agents.skill_agent import SkillAgent, TaskConfig
from imrl_jax.agents.skills import read_snapshot, skills_digest, skills_from_snapshot, stack_skills
from imrl_jax.runtime.lanes import Chunk, run_lanes, run_signature
from imrl_jax.runtime.variates import variate_block


def run_tasks_batch(
    config: TaskConfig,
    sources: Sequence[tuple[str | Path | Mapping, Sequence[int], Sequence[int]]],
    labels: Sequence[str] | None = None,
    progress: bool = True,
    checkpoint: str | Path | None = None,
    checkpoint_every_s: float = 300.0,
) -> list[TaskResults]:
    """Several task-phase runs in one vmapped call (all their lanes advance together).

    sources: per run (snapshot, seeds, snapshot_indices): lane k of a run uses development seed
    snapshot_indices[k] of the snapshot and the RNG seed seeds[k]. Returns one TaskResults per run.
    checkpoint: a file to keep the lanes' state in while running, so that an interrupted call started again with
    the same arguments continues where it was (`run_lanes`).
    """
    if not sources:
        raise ValueError("sources must not be empty")
    check_checkpoint_path(checkpoint)
    labels = list(labels) if labels is not None else [f"run{i}" for i in range(len(sources))]
    parts, keys, sizes = [], [], []
    for (snapshot, seeds, idx), lab in zip(sources, labels, strict=True):
        seeds, idx = [int(s) for s in seeds], [int(i) for i in idx]
        if not seeds or len(seeds) != len(idx):
            raise ValueError(f"{lab}: seeds and snapshot indices must be non-empty and of equal length")
        snap = read_snapshot(snapshot)
        name = str(snapshot) if isinstance(snapshot, str | Path) else f"snapshot of {lab}"
        parts += [skills_from_snapshot(snap, i, config, name) for i in idx]
        keys += [jax.random.PRNGKey(s) for s in seeds]
        sizes.append(seeds)
    skills = stack_skills(parts, config.protocol.n_valleys)
    agent = SkillAgent(config, int(skills.option_w.shape[1]))
    carry = jax.vmap(agent.init)(jnp.stack(keys), skills)
    signature = run_signature(config, layout="action_last", variates=variate_block(config.protocol.chunk_steps),
                              labels=labels, sources=[
        [src if isinstance(src, str | Path) else "dict", se, ix] for src, se, ix in sources])
    chunk = functools.partial(Chunk(agent), donate=True)
    p = config.protocol
    carry, steps, timings = run_lanes(chunk, carry, skills, p.n_episodes, p.chunk_steps, p.step_cap, progress,
                                      "tasks " + "+".join(labels), checkpoint, signature, checkpoint_every_s)
    lengths, tasks, solved = records_to_arrays(carry.record)
    out, start = [], 0
    for seeds, lab in zip(sizes, labels, strict=True):
        sl = slice(start, start + len(seeds))
        out.append(TaskResults(config=config, seeds=seeds, steps_per_episode=lengths[sl], tasks=tasks[sl],
                               solved=solved[sl], total_steps=steps, timings=dict(timings), label=lab))
        start += len(seeds)
    return out


def run_and_save(items: Sequence[tuple[Any, str | Path | Mapping | None, Sequence[int], str, str | Path, str | Path]],
                 progress: bool = True) -> list[str]:
    """Run task-phase settings one after another and save each. items: (config, snapshot, seeds, label, folder,
    checkpoint); a skill setting (TaskConfig) runs as `run_tasks_batch(config, [(snapshot, seeds, seeds)],
    [label], checkpoint=...)`, the flat agent (FlatConfig, snapshot None) as `run_flat`; each is written to
    its folder (`TaskResults.save`, its identity with the skills digest of the snapshot). Every folder is claimed
    before the first setting runs (`files.claim`: one of another run, or not writable, raises at once). A finished
    setting survives an interruption of the others. Returns the folders."""
    done, digests = [], []
    for config, snapshot, seeds, _, folder, ckpt in items:  # every folder checked before any setting runs
        seeds = [int(x) for x in seeds]
        digest = None if isinstance(config, FlatConfig) else skills_digest(snapshot, seeds, config)
        files.claim(folder, task_identity(config, seeds, digest))
        check_checkpoint_path(ckpt)
        digests.append(digest)
    for (config, snapshot, seeds, label, folder, ckpt), digest in zip(items, digests, strict=True):
        seeds = [int(x) for x in seeds]
        if isinstance(config, FlatConfig):
            r = run_flat(config, seeds, progress=progress, checkpoint=ckpt)
        else:
            r = run_tasks_batch(config, [(snapshot, seeds, seeds)], [label], progress=progress, checkpoint=ckpt)[0]
        r.save(folder, skills=digest)
        done.append(str(folder))
    return done


def check_checkpoint_path(checkpoint: str | Path | None) -> None:
    """Raise at once (before any compile) where a checkpoint cannot be written: its folder is not writable or a
    file, or a folder is in its place; remove the temporary files a killed write of it left."""
    if checkpoint is None:
        return
    path = Path(checkpoint)
    if path.is_dir():
        raise files.FileFormatError(f"checkpoint {path} is a folder, not a file; delete it or choose another --out")
    files.check_writable(path.parent, "checkpoint folder")
    files.clean_stray_tmp(path.parent)


def run_tasks(
    config: TaskConfig,
    snapshot: str | Path | Mapping,
    seeds: Sequence[int] = (0,),
    snapshot_indices: Sequence[int] | None = None,
    progress: bool = True,
) -> TaskResults:
    """The task phase over the skills of a development snapshot, one lane per seed (vmapped).

    Lane k uses development seed snapshot_indices[k] (default k) and RNG seed seeds[k].
    Returns TaskResults with steps_per_episode (n_seeds, n_episodes).
    """
    seeds = [int(s) for s in seeds]
    idx = list(range(len(seeds))) if snapshot_indices is None else [int(i) for i in snapshot_indices]
    return run_tasks_batch(config, [(snapshot, seeds, idx)], ["skills"], progress)[0]



def run_flat(config: FlatConfig, seeds: Sequence[int] = (0,), progress: bool = True,
             checkpoint: str | Path | None = None, checkpoint_every_s: float = 300.0) -> TaskResults:
    """The flat baseline for every seed (vmapped). Returns TaskResults with steps_per_episode
    (n_seeds, n_episodes). checkpoint: as in `run_tasks_batch` (an interrupted call continues)."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds must not be empty")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    check_checkpoint_path(checkpoint)
    agent = FlatAgent(config)
    carry = jax.vmap(agent.init)(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    p = config.protocol
    signature = run_signature(config, layout="action_last", variates=variate_block(p.chunk_steps), seeds=seeds)
    carry, steps, timings = run_lanes(functools.partial(Chunk(agent), donate=True), carry, None, p.n_episodes,
                                      p.chunk_steps, p.step_cap, progress, "flat", checkpoint, signature,
                                      checkpoint_every_s)
    lengths, tasks, solved = records_to_arrays(carry.record)
    return TaskResults(config=config, seeds=seeds, steps_per_episode=lengths, tasks=tasks, solved=solved,
                       total_steps=steps, timings=timings, label="flat")

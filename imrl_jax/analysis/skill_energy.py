"""How much energy a lane's skills leave across their way: the cross-axis energy while a skill runs.

A skill from valley a to a neighbour b pumps energy along the axis a and b differ in; a task into a valley is
solved only with both axes' energy low (`MultiValley.axis_energy`), so the energy a skill leaves on the other axis
predicts which task-phase lanes solve (docs/tasks.md). Used by experiments/studies/skill_energy.py.
"""

from __future__ import annotations

import numpy as np

from imrl_jax.agents.skills import cluster_valleys
from imrl_jax.envs.multivalley import MultiValley


def cross_axis_energy(env: MultiValley, table, pos, vel, choice, min_steps: int = 200):
    """The mean cross-axis energy of each skill between two neighbouring valleys, over the logged steps it ran in
    its source valley.

    table: one lane's skill table (`SkillTable` fields as numpy or JAX arrays, no lane axis); pos, vel (T, 2)
    float, the state each logged step starts from (unscaled, as `env.axis_energy` takes them); choice (T,) int,
    the choice that acted in that step (as `TaskState.choice`: a skill slot < O, or O + a for a primitive action).
    A skill counts only with at least `min_steps` such steps; diagonal pairs (no single axis) and skills within one
    valley are left out.

    Returns ({(a, b): mean energy of the axis across a -> b}, the mean over every counted step of every counted
    skill, NaN if none); energies in the domain's units (0 at rest at a valley centre, 2g/3 on a ridge)."""
    energy = env.axis_energy(pos, vel)
    valley = np.asarray(env.valley_index(pos))
    valley_of = cluster_valleys(env, table)
    src, dst, ok = (np.asarray(getattr(table, f)) for f in ("option_src", "option_dst", "option_valid"))
    per, chunks = {}, []
    for o in np.flatnonzero(ok):
        if o == 0 or not (0 <= src[o] < len(valley_of) and 0 <= dst[o] < len(valley_of)):
            continue
        a, b = int(valley_of[src[o]]), int(valley_of[dst[o]])
        n = env.n_valleys
        if a == b or (a % n != b % n and a // n != b // n):
            continue  # not two neighbours (a diagonal pair has no single axis)
        cross = 1 if a % n != b % n else 0  # a and b differ in x: the skill pumps x, y is across
        m = (choice == o) & (valley == a)
        if m.sum() >= min_steps:
            per[(a, b)] = float(energy[m, cross].mean())
            chunks.append(energy[m, cross])
    return per, (float(np.concatenate(chunks).mean()) if chunks else float("nan"))

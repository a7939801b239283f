"""The task phase's skills-only reading (`TaskConfig.fallback="nearest_skill"`): nodes whose cluster starts no skill
join the cluster of the nearest node that has one, so the task policy never needs a primitive."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import replace
from test_tasks import SMALL, handmade_snapshot

from imrl_jax.agents import skill_agent as SA
from imrl_jax.agents import skills as S

ONLY_01 = [(0, 1), (1, 0)]  # valleys 2 and 3 start no skill


def _reference(nodes, cluster, valid, has_skill):
    """Plain loops: each valid node of a skill-less cluster takes the cluster of its nearest node with a skill."""
    out = list(cluster)
    for i in range(len(nodes)):
        if not valid[i] or cluster[i] in has_skill:
            continue
        best, best_d = None, math.inf
        for j in range(len(nodes)):
            if valid[j] and cluster[j] in has_skill:
                d = sum((float(a) - float(b)) ** 2 for a, b in zip(nodes[i], nodes[j], strict=True))
                if d < best_d:
                    best, best_d = j, d
        out[i] = cluster[best]
    return out


def test_relabel_matches_a_scalar_reference_and_keeps_skill_clusters():
    snap = handmade_snapshot(1, skills=ONLY_01)
    table = {f: np.asarray(snap[f"table/{f}"][0]) for f in S.TABLE_FIELDS}
    rng = np.random.default_rng(0)
    table["nodes"] = table["nodes"] + rng.normal(0, 0.01, table["nodes"].shape).astype(np.float32)  # break ties
    got = S.relabel_skill_less(table)
    want = _reference(table["nodes"], table["node_cluster"].tolist(), table["node_valid"], {0, 1})
    assert got.tolist() == want
    valid = table["node_valid"]
    assert set(got[valid].tolist()) == {0, 1}
    keep = valid & np.isin(table["node_cluster"], [0, 1])
    assert np.array_equal(got[keep], table["node_cluster"][keep])
    assert np.array_equal(got[~valid], table["node_cluster"][~valid])  # invalid slots untouched


def test_relabel_leaves_a_table_without_skills_as_it_is():
    snap = handmade_snapshot(1, skills=[])
    table = {f: np.asarray(snap[f"table/{f}"][0]) for f in S.TABLE_FIELDS}
    assert np.array_equal(S.relabel_skill_less(table), table["node_cluster"])


def test_skills_only_never_offers_a_primitive_where_the_default_does():
    snap = handmade_snapshot(1, skills=ONLY_01)
    for fallback, prim_anywhere in (("primitives", True), ("nearest_skill", False)):
        cfg = replace(SMALL, fallback=fallback)
        skills = S.stack_skills([S.skills_from_snapshot(snap, 0, cfg)])
        one = jax.tree.map(lambda x: x[0], skills)
        agent = SA.SkillAgent(cfg, int(skills.option_w.shape[1]))
        clusters = np.unique(np.asarray(one.table.node_cluster)[np.asarray(one.table.node_valid)])
        masks = [np.asarray(agent.choices_available(one.table, jnp.asarray(int(c)), one.cut_off)) for c in clusters]
        assert any(m[agent.n_options:].any() for m in masks) == prim_anywhere
        assert all(m[1:agent.n_options].any() or prim_anywhere for m in masks)  # a skill everywhere when skills-only


def test_an_unknown_fallback_is_refused_by_name():
    with pytest.raises(ValueError, match="TaskConfig.fallback"):
        SA.TaskConfig(fallback="explore")

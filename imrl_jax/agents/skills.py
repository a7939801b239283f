"""The skill set a task phase starts from, read from a development snapshot (paper §3.2.2, §4.1.3).

Per lane: the frozen skill table (graph nodes, their clusters, the skills' source and target clusters), the skills'
option values and CMAC offsets, and which clusters are cut off (no chain of skills from them reaches every
valley). `skills_from_snapshot` reads and checks one development seed's skills, `stack_skills` lays lanes out in
fixed-capacity arrays (`Capacity`) for a batch; a lane's numbers do not depend on the capacities as long as they
hold its skills (tested), so lanes of different settings can share a batch.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from imrl_jax import files
from imrl_jax.envs.multivalley import MultiValley
from imrl_jax.files import TABLE_FIELDS
from imrl_jax.learn import options
from imrl_jax.learn.options import SkillTable

# Candidates per node of the step's local nearest-node search (`SkillAgent.search_batch`; not a paper parameter:
# the answer is the full search's). 64 of ~550 nodes: on Figure 7's states every lane of a 10-lane batch was within
# its anchor's safe radius on 91 % of the steps (32: 42 %, 128: 99.7 %; docs/runtime.md).
SEARCH_CANDIDATES = 64
# Batches of at most this many node slots search every node: there the full search costs about what the local
# one's gather, radius test and branch cost (10 lanes of 244 slots: 20.9 against 20.1 µs per step; of 384-585
# slots the local search saves 17-22 %).
SEARCH_MIN_NODES = 256


@struct.dataclass
class Skills:
    """The frozen skills of one lane (stack along a leading lane axis)."""

    table: SkillTable
    option_offsets: jax.Array  # (O, tilings, d)
    option_w: jax.Array  # (O, n_actions, tilings, tiles)
    cut_off: jax.Array  # (C,) bool per cluster id: no chain of skills from it reaches every valley
    nodes: options.FrozenNodes  # the table's nodes laid out for the step's search (`options.nearest_cluster_frozen`)


def read_snapshot(snapshot: str | Path | Mapping) -> Mapping[str, np.ndarray]:
    """A snapshot written by the developmental period (a path, read as `files.Snapshot`) or the same mapping of
    arrays; a missing, corrupted or foreign file raises `files.FileFormatError` naming it."""
    if isinstance(snapshot, Mapping):
        return snapshot
    path = Path(snapshot)
    if not path.exists():
        raise FileNotFoundError(
            f"development snapshot {path} not found: run the developmental period with this step in "
            "DevelopmentConfig.snapshot_steps (it writes <folder>/snapshot_<step>.npz)"
        )
    return files.load_snapshot(path)


def skills_from_snapshot(snap: Mapping[str, np.ndarray], index: int, config, name: str = "snapshot"):
    """Host side: the skills of development seed `index` as numpy arrays (table fields, offsets, values), checked
    against `config` (a `TaskConfig`: its option coding and number of valleys)."""
    missing = [k for k in ("option_w", "option_offsets", *(f"table/{f}" for f in TABLE_FIELDS)) if k not in snap]
    if missing:
        raise ValueError(f"{name} lacks {missing}; is it a snapshot written by run_development?")
    n_seeds = int(snap["option_w"].shape[0])
    if not 0 <= index < n_seeds:
        raise ValueError(f"{name} holds {n_seeds} development seeds, seed index {index} requested")
    w = np.asarray(snap["option_w"][index])
    off = np.asarray(snap["option_offsets"][index])
    oc = config.options
    tiles = math.prod(n + 1 for n in oc.resolutions)
    env = MultiValley(config.protocol.n_valleys)
    want_w = (env.n_actions, oc.n_tilings, tiles)
    if w.ndim != 4 or w.shape[1:] != want_w:
        raise ValueError(
            f"{name}: option_w per seed has shape {w.shape}, the config's option CMAC needs (O, *{want_w}) "
            f"(resolutions {oc.resolutions}, {oc.n_tilings} tilings, {env.n_actions} actions): snapshot/config "
            "mismatch"
        )
    if off.shape != (w.shape[0], oc.n_tilings, env.obs_dim):
        raise ValueError(f"{name}: option_offsets per seed has shape {off.shape}, expected "
                         f"{(w.shape[0], oc.n_tilings, env.obs_dim)}: snapshot/config mismatch")
    table = {f: np.asarray(snap[f"table/{f}"][index]) for f in TABLE_FIELDS}
    if "table/scale" in snap:  # the graph's coordinates are s ⊙ scale (SkillTable.scale)
        table["scale"] = np.asarray(snap["table/scale"][index], np.float32)
        if table["scale"].shape != (env.obs_dim,) or not np.all(np.isfinite(table["scale"]) & (table["scale"] > 0)):
            raise ValueError(f"{name}: table/scale per seed must be {env.obs_dim} finite values > 0, got "
                             f"{table['scale']!r}")
    if table["option_src"].shape != (w.shape[0],):
        raise ValueError(f"{name}: the skill table has {table['option_src'].shape} option slots but option_w has "
                         f"{w.shape[0]}")
    if table["nodes"].ndim != 2 or table["nodes"].shape[1] != env.obs_dim:
        raise ValueError(f"{name}: table nodes have shape {table['nodes'].shape}, expected (N, {env.obs_dim})")
    if not np.all(np.isfinite(table["nodes"][table["node_valid"]])):
        raise ValueError(f"{name}: table nodes contain NaN or inf")
    if getattr(config, "fallback", "primitives") == "nearest_skill":
        table["node_cluster"] = relabel_skill_less(table)
    return table, off, w


def relabel_skill_less(table: Mapping[str, np.ndarray]) -> np.ndarray:
    """Host side: (N,) int32 node clusters in which every valid node whose cluster starts no skill takes the cluster
    of the nearest valid node (scaled state, Euclidean; the first such node on ties) whose cluster starts one.
    Unchanged where no cluster starts a skill. The task phase's skills-only reading (`TaskConfig.fallback`)."""
    cluster = np.asarray(table["node_cluster"], np.int32).copy()
    valid = np.asarray(table["node_valid"], bool)
    ok = np.asarray(table["option_valid"], bool).copy()
    ok[options.EXPLORATION] = False
    src = np.asarray(table["option_src"])[ok]
    with_skill = valid & np.isin(cluster, src[src >= 0])
    lost = valid & ~with_skill
    if not with_skill.any() or not lost.any():
        return cluster
    nodes = np.asarray(table["nodes"], np.float64)
    anchors = np.flatnonzero(with_skill)
    d2 = ((nodes[lost][:, None, :] - nodes[anchors][None, :, :]) ** 2).sum(-1)
    cluster[lost] = cluster[anchors[np.argmin(d2, axis=1)]]
    return cluster


def skills_digest(snapshot: str | Path | Mapping, indices: Sequence[int], config) -> str:
    """A hash of the skills that lanes with development seeds `indices` of `snapshot` start from (graph nodes,
    clusters, skill slots, option values and offsets). Two settings with the same digest, config and RNG seeds
    give the same task-phase results, so one run serves both."""
    snap = read_snapshot(snapshot)
    h = hashlib.sha1()
    for i in indices:
        table, off, w = skills_from_snapshot(snap, int(i), config)
        for a in (*(table[f] for f in TABLE_FIELDS), *([table["scale"]] if "scale" in table else []), off, w):
            a = np.ascontiguousarray(a)
            h.update(str((a.dtype, a.shape)).encode())
            h.update(a.tobytes())
    return h.hexdigest()


def cluster_valleys(env: MultiValley, table: SkillTable) -> np.ndarray:
    """Host side: the valley of each cluster of one lane's table (majority of its nodes; −1 for a cluster id
    without nodes): (max cluster + 1,) int32."""
    valid = np.asarray(table.node_valid)
    nodes = np.asarray(table.nodes)[valid]
    if getattr(table, "scale", None) is not None:  # graph coordinates back to the scaled state
        nodes = nodes / np.asarray(table.scale, np.float32)
    low, high = env.bounds
    node_valley = np.asarray(env.valley_index(low[:2] + nodes[:, :2] * (high[:2] - low[:2])))
    node_cluster = np.asarray(table.node_cluster)[valid]
    out = np.full(int(node_cluster.max(initial=-1)) + 1, -1, np.int32)
    for c in np.unique(node_cluster):
        out[c] = np.bincount(node_valley[node_cluster == c]).argmax()
    return out


def cut_off_clusters(env: MultiValley, table) -> np.ndarray:
    """Host side: (C,) bool over the cluster ids of one lane's table (C = max id + 1): True for a cluster with nodes
    from which no chain of valid skills (source → target cluster) reaches a cluster of every valley. A car there
    can never get to some task's target valley over the skills alone."""
    valley = cluster_valleys(env, table)
    n = len(valley)
    out = np.zeros(n, bool)
    if n == 0:
        return out
    src, dst, ok = (np.asarray(getattr(table, f)) for f in ("option_src", "option_dst", "option_valid"))
    keep = ok & (src >= 0) & (dst >= 0) & (src < n) & (dst < n)
    graph = coo_matrix((np.ones(int(keep.sum())), (src[keep], dst[keep])), shape=(n, n)).tocsr()
    reach = np.isfinite(shortest_path(graph, directed=True, unweighted=True))  # reach[i, i] is True
    has_nodes = valley >= 0
    for c in np.flatnonzero(has_nodes):
        out[c] = len(set(valley[reach[c] & has_nodes].tolist())) < env.n_valleys ** 2
    return out


class Capacity(NamedTuple):
    """Array capacities of a batch of lanes' skills (`stack_skills`): node slots, option slots, cluster ids (the
    `cut_off` length) and the frozen search's key multiplier k (a power of two). A lane's numbers do not depend on
    them as long as they hold its own skills (tested), so lanes of different settings can share a batch."""

    nodes: int
    options: int
    clusters: int
    k: int


def skills_capacity(parts: Sequence[tuple[dict, np.ndarray, np.ndarray]], n_valleys: int = 2) -> Capacity:
    """The smallest `Capacity` that holds every lane of `parts` (nodes and skills are filled from index 0 by
    `options.build`)."""
    return _capacity_and_cuts(parts, n_valleys)[0]


def _capacity_and_cuts(parts, n_valleys: int) -> tuple[Capacity, list[np.ndarray]]:
    env = MultiValley(n_valleys)
    cuts = [cut_off_clusters(env, SimpleNamespace(**t)) for t, _, _ in parts]
    n_nodes = max(1, max(int(np.flatnonzero(t["node_valid"]).max(initial=-1)) + 1 for t, _, _ in parts))
    n_opts = max(1, max(int(np.flatnonzero(t["option_valid"]).max(initial=0)) + 1 for t, _, _ in parts))
    k = max(int(options.frozen_nodes(SimpleNamespace(**t)).k) for t, _, _ in parts)
    return Capacity(n_nodes, n_opts, max(1, max(len(c) for c in cuts)), k), cuts


def _fit(a: np.ndarray, n: int, fill) -> np.ndarray:
    """`a` cut or padded with `fill` to n entries along its first axis."""
    a = np.asarray(a)
    if a.shape[0] >= n:
        return a[:n]
    return np.concatenate([a, np.full((n - a.shape[0], *a.shape[1:]), fill, a.dtype)])


def stack_skills(parts: Sequence[tuple[dict, np.ndarray, np.ndarray]], n_valleys: int = 2,
                 capacity: Capacity | None = None) -> Skills:
    """Stack lanes, trimming the node and option capacities to what some lane uses (a smaller nearest-node search
    and smaller value tables), or fitting them to `capacity` (at least `skills_capacity(parts)`; a ValueError
    names what does not fit). The nodes get `SEARCH_CANDIDATES` candidates each for the step's local search where
    the node capacity exceeds `SEARCH_MIN_NODES`, none otherwise."""
    need, cuts = _capacity_and_cuts(parts, n_valleys)
    cap = need if capacity is None else Capacity(*capacity)
    short = [f for f, a, b in zip(Capacity._fields, cap, need, strict=True) if a < b]
    if short:
        raise ValueError(f"capacity {tuple(cap)} is too small for these skills (need {tuple(need)}): {short}")
    tables, offs, ws, cut_off = [], [], [], np.zeros((len(parts), cap.clusters), bool)
    for i, ((t, off, w), c) in enumerate(zip(parts, cuts, strict=True)):
        tables.append(SkillTable(
            nodes=jnp.asarray(_fit(t["nodes"], cap.nodes, 0.0), jnp.float32),
            node_cluster=jnp.asarray(_fit(t["node_cluster"], cap.nodes, -1), jnp.int32),
            node_valid=jnp.asarray(_fit(t["node_valid"], cap.nodes, False), bool),
            option_src=jnp.asarray(_fit(t["option_src"], cap.options, -1), jnp.int32),
            option_dst=jnp.asarray(_fit(t["option_dst"], cap.options, -1), jnp.int32),
            option_valid=jnp.asarray(_fit(t["option_valid"], cap.options, False), bool),
            scale=jnp.asarray(t["scale"], jnp.float32) if t.get("scale") is not None else None,
        ))
        offs.append(jnp.asarray(_fit(off, cap.options, 0.0), jnp.float32))
        ws.append(jnp.asarray(_fit(w, cap.options, 0.0), jnp.float32))
        cut_off[i, : len(c)] = c
    n_near = SEARCH_CANDIDATES if cap.nodes > SEARCH_MIN_NODES else 0
    nodes = jax.tree.map(lambda *a: jnp.stack(a), *[options.frozen_nodes(tb, cap.k, n_near) for tb in tables])
    return Skills(table=options.stack(tables), option_offsets=jnp.stack(offs), option_w=jnp.stack(ws),
                  cut_off=jnp.asarray(cut_off), nodes=nodes)



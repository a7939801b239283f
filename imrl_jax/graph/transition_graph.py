"""The transition graph that FIGE / IFIGE produce and OGAHC consumes (paper §3.2.1).

Host-side plain data: numpy arrays and scipy.sparse matrices, no JAX.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp


@dataclasses.dataclass(frozen=True)
class TransitionGraph:
    """A graph over `n` nodes in the agent's [0, 1]-scaled state space.

    nodes: (n, dim) float64 node positions.
    counts: (n, n) scipy.sparse CSR, pooled over actions; counts[v, v'] = number of exemplar transitions whose
        edge goes v -> v' (IFIGE: v' = NN_{V∖{v}}(s'); FIGE: v' = NN_V(s')).
    action_counts: (n_actions, n, n) per-action counts, one CSR matrix per action, summing to `counts`.
    """

    nodes: np.ndarray
    counts: sp.csr_matrix
    action_counts: tuple[sp.csr_matrix, ...]

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def dim(self) -> int:
        return int(self.nodes.shape[1])

    @property
    def weights(self) -> sp.csr_matrix:
        """Row-normalised pooled edge weights P(v' | v); rows without outgoing edges stay zero."""
        out = np.asarray(self.counts.sum(axis=1)).ravel()
        inv = np.divide(1.0, out, out=np.zeros_like(out, dtype=np.float64), where=out > 0)
        return sp.csr_matrix(sp.diags(inv) @ self.counts)

    def action_weights(self, action: int) -> sp.csr_matrix:
        """Row-normalised edge weights under one action: w^a_{vv'} = N^a_{vv'} / Σ_ṽ N^a_{vṽ} (Alg. 1 line 15)."""
        c = self.action_counts[action]
        out = np.asarray(c.sum(axis=1)).ravel()
        inv = np.divide(1.0, out, out=np.zeros_like(out, dtype=np.float64), where=out > 0)
        return sp.csr_matrix(sp.diags(inv) @ c)

    @staticmethod
    def from_edges(nodes: np.ndarray, src: np.ndarray, dst: np.ndarray, actions: np.ndarray, n_actions: int):
        """Build from edge lists (one entry per exemplar transition)."""
        n = int(nodes.shape[0])
        src = np.asarray(src, dtype=np.int64)
        dst = np.asarray(dst, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        per_action = tuple(
            sp.csr_matrix(
                (np.ones(int(np.sum(actions == a))), (src[actions == a], dst[actions == a])), shape=(n, n)
            )
            for a in range(n_actions)
        )
        pooled = sp.csr_matrix((np.ones(src.shape[0]), (src, dst)), shape=(n, n))
        return TransitionGraph(nodes=np.asarray(nodes, dtype=np.float64), counts=pooled, action_counts=per_action)


def action_balanced(graph: TransitionGraph) -> TransitionGraph:
    """The graph with each node's exemplar transitions reweighted so that every action present at the node carries
    the same share: an exemplar of node v taken with action a counts N_v / (m_v · N_{v,a}) (N_v exemplars of v,
    m_v distinct actions among them, N_{v,a} those with action a). A node keeps its total count N_v, so count-based
    readings keep their sample sizes, and its pooled row is then the mean over its actions of the per-action rows:
    the walk under uniformly random actions rather than under the policy that happened to gather the exemplars.
    Counts become non-integer; `action_counts` are reweighted alike."""
    n = graph.n_nodes
    per = [sp.csr_matrix(c, dtype=np.float64) for c in graph.action_counts]
    n_va = np.stack([np.asarray(c.sum(axis=1)).ravel() for c in per])  # (A, n)
    n_v = n_va.sum(axis=0)
    m_v = (n_va > 0).sum(axis=0)
    if not np.allclose(n_v, np.asarray(graph.counts.sum(axis=1)).ravel()):
        raise ValueError("action_balanced needs per-action counts that sum to the pooled counts")
    out = []
    for a in range(len(per)):
        f = np.divide(n_v, m_v * n_va[a], out=np.zeros(n), where=n_va[a] > 0)
        out.append(sp.csr_matrix(sp.diags(f) @ per[a]))
    pooled = sp.csr_matrix(sum(out, sp.csr_matrix((n, n))))
    return TransitionGraph(nodes=graph.nodes, counts=pooled, action_counts=tuple(out))


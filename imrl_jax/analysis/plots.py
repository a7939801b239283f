"""Pictures of transition graphs (the paper's Figure 4): a 2-D Isomap embedding of graph shortest-path distances."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import shortest_path

from imrl_jax.graph.transition_graph import TransitionGraph


def graph_distances(graph: TransitionGraph) -> np.ndarray:
    """(n, n) shortest-path lengths over the graph's edges, directions ignored, each edge as long as the Euclidean
    distance between its nodes. Pairs in different components get 1.5x the largest finite distance, so that Isomap
    (which needs a connected neighbourhood graph) places the components apart instead of failing."""
    c = sp.coo_matrix(graph.counts)
    keep = c.row != c.col
    rows, cols = c.row[keep], c.col[keep]
    length = np.linalg.norm(graph.nodes[rows] - graph.nodes[cols], axis=1)
    length = np.maximum(length, 1e-12)  # a zero entry would read as "no edge"
    n = graph.n_nodes
    adj = sp.csr_matrix((length, (rows, cols)), shape=(n, n))
    dist = shortest_path(adj, directed=False)
    finite = np.isfinite(dist)
    far = 1.5 * dist[finite].max() if np.any(finite & (dist > 0)) else 1.0
    dist[~finite] = far
    return dist


def embed_graph(graph: TransitionGraph, n_neighbors: int = 10, seed: int = 0) -> np.ndarray:
    """(n, 2) Isomap embedding (scikit-learn, metric='precomputed') of `graph_distances`."""
    from sklearn.manifold import Isomap

    n = graph.n_nodes
    if n < 3:
        return np.column_stack([np.arange(n, dtype=float), np.zeros(n)])
    iso = Isomap(n_neighbors=min(n_neighbors, n - 1), n_components=2, metric="precomputed")
    return iso.fit_transform(graph_distances(graph))


def plot_transition_graph(
    graph: TransitionGraph,
    labels=None,
    ax=None,
    *,
    positions: np.ndarray | None = None,
    label_name: str = "label",
    cmap: str = "tab10",
    node_size: float = 12.0,
    edge_alpha: float = 0.15,
    legend: bool = True,
):
    """Draw `graph` with nodes coloured by `labels` (n,) ints (valley, cluster; -1 = grey) and its edges.

    positions: (n, 2) node coordinates; default the Isomap embedding. Returns (ax, positions).
    """
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    n = graph.n_nodes
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    pos = embed_graph(graph) if positions is None else np.asarray(positions, dtype=float)
    if pos.shape != (n, 2):
        raise ValueError(f"positions must have shape ({n}, 2), got {pos.shape}")
    labels = np.zeros(n, int) if labels is None else np.asarray(labels)
    if labels.shape != (n,):
        raise ValueError(f"labels must have shape ({n},), got {labels.shape}")
    c = sp.coo_matrix(graph.counts)
    keep = c.row != c.col
    segments = np.stack([pos[c.row[keep]], pos[c.col[keep]]], axis=1)
    ax.add_collection(LineCollection(segments, colors="k", linewidths=0.5, alpha=edge_alpha, zorder=1))
    colours = plt.get_cmap(cmap)
    for lab in np.unique(labels):
        sel = labels == lab
        colour = "0.6" if lab < 0 else colours(int(lab) % colours.N)
        ax.scatter(pos[sel, 0], pos[sel, 1], s=node_size, color=colour, label=f"{label_name} {lab}", zorder=2)
    if legend and len(np.unique(labels)) > 1:
        ax.legend(fontsize=8, markerscale=1.5, loc="best")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.autoscale_view()
    return ax, pos

"""Host-side pictures of the octopus arm: draw into an axis, render to an RGB array, animate to a GIF.

All functions take `EnvState`s of one arm (or a trajectory: an `EnvState` with a leading time axis, or a list).
"""

from __future__ import annotations

import numpy as np

ARM_FACE = "#f4b183"
ARM_EDGE = "#7f3f1f"
TARGET_COLOURS = ("tab:blue", "tab:green", "tab:purple", "tab:red", "tab:olive")
DEFAULT_LIMITS = ((-2.0, 16.0), (-6.0, 6.0))


def _nodes(env, state) -> np.ndarray:
    """(2, N+1, 2) node positions [upper, lower] of one arm, as numpy."""
    return np.asarray(env.all_nodes(state), dtype=np.float64)


def _target_items(targets):
    """Normalise `targets` (None, an (x, y), a list of points, or a {label: (x, y)} dict) to [(label, xy)]."""
    if targets is None:
        return []
    if isinstance(targets, dict):
        return [(str(k), np.asarray(v, float)) for k, v in targets.items()]
    arr = np.asarray(targets, float)
    if arr.shape == (2,):
        return [("", arr)]
    return [("", np.asarray(t, float)) for t in arr]


def draw_arm(
    ax,
    env,
    state,
    params=None,
    targets=None,
    face=ARM_FACE,
    edge=ARM_EDGE,
    alpha=1.0,
    nodes=True,
    limits=DEFAULT_LIMITS,
    surface=True,
):
    """Draw one arm: compartments as quadrilaterals, the 24 observed nodes as small black dots (as in the paper's
    Figure 8), the base pair and its pivot; targets as labelled stars. Without `targets`, a task-mode `params`
    draws its target. Returns `ax`."""
    from matplotlib.patches import Polygon

    pts = _nodes(env, state)
    up, lo = pts[0], pts[1]
    for k in range(env.n_compartments):
        quad = np.array([up[k], up[k + 1], lo[k + 1], lo[k]])
        ax.add_patch(Polygon(quad, closed=True, fc=face, ec=edge, lw=0.8, alpha=alpha))
    if nodes:
        free = np.concatenate([up[1:], lo[1:]])
        ax.plot(free[:, 0], free[:, 1], "o", color="k", ms=2.0, alpha=alpha)
        ax.plot([up[0, 0], lo[0, 0]], [up[0, 1], lo[0, 1]], "-", color="k", lw=2.0, alpha=alpha)
        ax.plot(*env.base_centre, "s", color="k", ms=4.0, alpha=alpha)
    if targets is None and params is not None and bool(np.asarray(params.has_target)):
        targets = {"target": np.asarray(params.target)}
    for i, (label, xy) in enumerate(_target_items(targets)):
        colour = TARGET_COLOURS[i % len(TARGET_COLOURS)]
        ax.plot(xy[0], xy[1], "*", color=colour, ms=14, mec="k", mew=0.6, zorder=5)
        if label:
            ax.annotate(label, xy, xytext=(6, 6), textcoords="offset points", fontsize=11, weight="bold")
    if limits is not None:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        if surface and params is not None and limits[1][1] > float(np.asarray(params.surface_level)):
            ax.axhline(float(np.asarray(params.surface_level)), color="tab:blue", lw=0.8, ls="--")
    ax.set_aspect("equal")
    return ax


def render_rgb(env, state, params=None, size=(6.0, 4.0), dpi=80, **kwargs) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of one arm (see `draw_arm` for kwargs)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size, dpi=dpi)
    try:
        draw_arm(ax, env, state, params, **kwargs)
        fig.tight_layout()
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)
    return rgb


def states_list(states) -> list:
    """A list of single-arm states from a list or from an `EnvState` with a leading time axis."""
    if isinstance(states, list | tuple):
        return list(states)
    import jax

    t = int(np.asarray(states.time).shape[0])
    return [jax.tree.map(lambda a, i=i: a[i], states) for i in range(t)]


def animate(env, states, path, params=None, targets=None, fps=10, size=(6.0, 4.0), dpi=80, trail=0, **kwargs):
    """Write an animation of a trajectory of states to `path` (a GIF, matplotlib's pillow writer).

    `trail` > 0 also draws the last `trail` arms faintly. Returns `path`.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    frames = states_list(states)
    if not frames:
        raise ValueError("animate needs at least one state")
    fig, ax = plt.subplots(figsize=size, dpi=dpi)

    def update(i):
        ax.clear()
        for j in range(max(0, i - trail), i):
            draw_arm(ax, env, frames[j], params, targets=targets, alpha=0.15, nodes=False, **kwargs)
        draw_arm(ax, env, frames[i], params, targets=targets, **kwargs)
        ax.set_title(f"t = {int(np.asarray(frames[i].time))}")
        return ()

    anim = FuncAnimation(fig, update, frames=len(frames), blit=False)
    try:
        anim.save(str(path), writer=PillowWriter(fps=fps))
    finally:
        plt.close(fig)
    return path

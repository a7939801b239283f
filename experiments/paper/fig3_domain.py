"""The paper's Figure 3: the 2D multi-valley domain h(x, y) = sin(3x) + sin(3y), valley indices and floors.

Left: the surface in 3D. Right: the top view with the valley indices i + n·j, their borders (dotted) and
floors (centre ± 2π/15, dashed; paper footnote 2).
Run: `python experiments/paper/fig3_domain.py [--n-valleys 2] [--out PATH]`.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from imrl_jax.envs.multivalley import MultiValley  # noqa: E402


def draw_domain(env: MultiValley, path: Path) -> Path:
    """Write the two-panel figure to `path` (PNG) and return it."""
    fig = plt.figure(figsize=(10, 4.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    g = np.linspace(env.low, env.high, 120)
    xx, yy = np.meshgrid(g, g)
    ax3.plot_surface(xx, yy, env.height(xx, yy), cmap="terrain", linewidth=0, antialiased=True)
    for v in range(env.n_total_valleys):
        cx, cy = np.asarray(env.valley_centre(v))
        ax3.text(cx, cy, env.height(cx, cy) + 0.3, str(v), ha="center", fontsize=12, weight="bold")
    ax3.set_xlabel("x")
    ax3.set_ylabel("y")
    ax3.set_zlabel("h(x, y)")
    ax3.set_title("surface sin(3x) + sin(3y)")
    ax2 = fig.add_subplot(1, 2, 2)
    env.render(ax=ax2)
    ax2.set_title("valley indices and floors (dashed)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)  # never leave a half-written file under the final name
    return path


def main(argv=None) -> Path:
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-valleys", type=int, default=2, help="valleys per axis (the paper: 2)")
    ap.add_argument("--out", type=Path, default=Path("results/fig3_domain/fig3_domain.png"))
    args = ap.parse_args(argv)
    if args.n_valleys < 1:
        ap.error(f"--n-valleys must be >= 1, got {args.n_valleys}")
    path = draw_domain(MultiValley(args.n_valleys), args.out)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()

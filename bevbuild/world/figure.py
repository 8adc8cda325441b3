"""The top-down PNG of a sequence: the static world coloured by the CARLA palette (each cell
the label of the highest surface, found by casting rays straight down), and the ego path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .mesh import Mesh


def topdown_labels(mesh: Mesh, extent, max_pixels: int = 1100) -> tuple[np.ndarray, float]:
    """(H, W) labels seen from above (0 where nothing), row 0 at the top (largest y)."""
    from ..open3d_loader import open3d

    o3d = open3d()
    x0, y0, x1, y1 = extent
    res = max((x1 - x0), (y1 - y0)) / max_pixels
    xs = np.arange(x0 + res / 2, x1, res)
    ys = np.arange(y1 - res / 2, y0, -res)
    top = float(mesh.vertices[:, 2].max()) + 10.0 if len(mesh) else 10.0
    scene = o3d.t.geometry.RaycastingScene()
    if len(mesh):
        scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles))
    labels = np.zeros((len(ys), len(xs)), np.uint16)
    rows = max(1, 200_000 // len(xs))  # a block of rows at a time: memory stays small
    for r0 in range(0, len(ys), rows):
        xx, yy = np.meshgrid(xs, ys[r0 : r0 + rows])
        rays = np.zeros((xx.size, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = xx.ravel(), yy.ravel(), top, -1.0
        out = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        hit = np.isfinite(out["t_hit"].numpy())
        block = np.zeros(len(rays), np.uint16)
        block[hit] = mesh.label[out["primitive_ids"].numpy()[hit]]
        labels[r0 : r0 + rows] = block.reshape(xx.shape)
    return labels, res


def write_topdown(
    path: str | Path,
    mesh: Mesh,
    extent,
    path_xy: np.ndarray,
    colors: np.ndarray,
    names: list[str],
    title: str,
) -> None:
    """Render the labelled map with the ego path and a legend of the classes present."""
    from ..atomic import atomic_file
    from ..plotting import pyplot

    plt = pyplot()
    from matplotlib.patches import Patch

    labels, _ = topdown_labels(mesh, extent)
    rgb = colors[np.clip(labels, 0, len(colors) - 1)].copy()
    rgb[labels == 0] = 255
    x0, y0, x1, y1 = extent
    aspect = (y1 - y0) / max(x1 - x0, 1e-6)
    fig, ax = plt.subplots(figsize=(9, max(3.0, min(18.0, 9 * aspect)) + 1.0), dpi=110)
    ax.imshow(rgb, extent=(x0, x1, y0, y1), interpolation="nearest")
    if len(path_xy):
        ax.plot(path_xy[:, 0], path_xy[:, 1], color="#ff2d2d", lw=1.6, label="ego path")
        ax.plot(path_xy[0, 0], path_xy[0, 1], "o", color="#00c000", ms=6, label="start")
        ax.plot(path_xy[-1, 0], path_xy[-1, 1], "s", color="#ff2d2d", ms=5, label="end")
    present = [int(c) for c in np.unique(labels) if c != 0]
    handles = [Patch(color=colors[c] / 255.0, label=names[c]) for c in present]
    handles += ax.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    with atomic_file(path, "wb") as f:
        fig.savefig(f, format="png", metadata={"Software": None})
    plt.close(fig)

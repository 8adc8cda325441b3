"""matplotlib for files, never a display: the figures bevbuild writes draw through `pyplot()`,
and share what a reader must find the same in every one of them: the colour of unobserved
cells, metre axes or a scale bar of a BEV grid, the sensor's marker, and keys of colours."""

from __future__ import annotations

import numpy as np

# One colour for cells no point fell in, in every figure (`show` and the report); no class
# of the shipped palettes is white.
UNOBSERVED = (1.0, 1.0, 1.0)
# Observed cells that belong to no query of an inference map.
NO_QUERY = (0.85, 0.85, 0.85)


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported on first use (the CLI starts without
    matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def grid_extent(grid_size: int, resolution_m: float) -> tuple[float, float, float, float]:
    """imshow's extent of a heading-up BEV grid in metres from the sensor: x to the right,
    y ahead (a cell's edges where the binning puts them: row 0 ends grid/2 cells ahead)."""
    half = grid_size * resolution_m / 2
    return (-half, half, -half, half)


def draw_sensor(ax, pose: tuple[float, float, float, float], span_m: float) -> None:
    """The sensor's marker: a dot at its position with an arrow along its heading."""
    right, ahead, d_right, d_ahead = pose
    length = 0.08 * span_m
    ax.annotate(
        "",
        xy=(right + length * d_right, ahead + length * d_ahead),
        xytext=(right, ahead),
        arrowprops={"arrowstyle": "-|>", "color": "red", "lw": 1.5, "mutation_scale": 9},
    )
    ax.plot([right], [ahead], marker="o", color="red", markersize=3.5, mec="white", mew=0.6)


def sensor_handle():
    """The legend entry of `draw_sensor`."""
    from matplotlib.lines import Line2D

    return Line2D([], [], color="red", marker="o", markersize=4, lw=1.5,
                  label="sensor, heading")  # fmt: skip


def swatches(colors, labels) -> list:
    """Legend handles: one filled square a (colour, label); white ones get an outline."""
    from matplotlib.patches import Patch

    return [
        Patch(facecolor=c, edgecolor="0.4" if min(c) > 0.95 else c, lw=0.6, label=label)
        for c, label in zip(colors, labels, strict=True)
    ]


def scale_bar(ax, grid_size: int, resolution_m: float) -> None:
    """A scale bar in pixel axes (an image drawn without extent): a round length about a
    quarter of the grid side, in its lower left corner, black on a white halo."""
    from matplotlib import patheffects

    side = grid_size * resolution_m
    length = _round_length(side / 4)
    cells = length / resolution_m
    x0, y0 = 0.06 * grid_size - 0.5, 0.92 * grid_size - 0.5
    halo = [patheffects.withStroke(linewidth=5, foreground="white")]
    ax.plot([x0, x0 + cells], [y0, y0], color="black", lw=2.5, solid_capstyle="butt",
            path_effects=halo)  # fmt: skip
    ax.text(x0 + cells / 2, y0 - 0.04 * grid_size, f"{length:g} m", ha="center", va="bottom",
            fontsize=8, color="black", path_effects=halo)  # fmt: skip


def _round_length(metres: float) -> float:
    """The largest of 1, 2, 5 times a power of ten not above `metres`."""
    if metres <= 0:
        return 1.0
    power = 10 ** np.floor(np.log10(metres))
    return float(max(m * power for m in (1, 2, 5) if m * power <= metres))

"""matplotlib for files, never a display: the figures bevbuild writes draw through `pyplot()`."""

from __future__ import annotations


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported on first use (the CLI starts without
    matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt

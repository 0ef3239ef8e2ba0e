"""Figures without a display: matplotlib's Agg backend, PNGs written atomically."""
from __future__ import annotations

from pathlib import Path

from geo_common.atomic import atomic_path


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def steps_axis(ax) -> None:
    """Gradient steps on the x axis as 50k, 1.5M: full numbers (200000) run into each other under the ticks."""
    from matplotlib.ticker import FuncFormatter

    short = lambda x, _: f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"  # noqa: E731
    ax.xaxis.set_major_formatter(FuncFormatter(short))


def save_figure(fig, path: str | Path) -> Path:
    """Write `fig` as PNG through a temp file and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:  # a filesystem error: a UserError naming `path`
            fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    return path

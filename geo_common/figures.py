"""Figures without a display: matplotlib's Agg backend, PNGs written atomically."""
from __future__ import annotations

from pathlib import Path

from geo_common.atomic import atomic_path


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path) -> Path:
    """Write `fig` as PNG through a temp file and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:  # a filesystem error: a UserError naming `path`
            fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    return path

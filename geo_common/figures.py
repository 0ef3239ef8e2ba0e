"""Figures without a display: matplotlib's Agg backend, PNG, PDF or SVG (by the file's suffix) written atomically."""
from __future__ import annotations

from pathlib import Path

from geo_common.atomic import atomic_path, begins_with, refuse_foreign
from geo_common.errors import UserError

# suffix → (matplotlib's format, the first bytes of such a file)
FORMATS = {".png": ("png", b"\x89PNG"), ".pdf": ("pdf", b"%PDF"), ".svg": ("svg", b"<?xml")}
# What matplotlib writes into every figure (PNG's Software, PDF's Producer, SVG's creator): every figure of these tools.
MADE_BY = b"matplotlib"


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# One look for every figure (the report's, geo-plot's): titles and legends at these sizes, a light grid.
TITLE_SIZE, SMALLEST_TITLE_SIZE, LEGEND_SIZE = 9.0, 6.0, 8


def panel_title(ax, *lines: str) -> None:
    """A panel's title: one or two lines (what is plotted, then the data or budget it shows), shrunk until it is no
    wider than its panel, so that side-by-side panels' titles never run into each other."""
    assert 1 <= len(lines) <= 2, lines
    title = ax.set_title("\n".join(lines), fontsize=TITLE_SIZE)
    renderer = ax.figure.canvas.get_renderer()
    width = ax.get_window_extent(renderer).width
    while title.get_window_extent(renderer).width > width and title.get_fontsize() > SMALLEST_TITLE_SIZE:
        title.set_fontsize(title.get_fontsize() - 0.5)


def finish_axes(ax, legend: bool = True, **legend_options) -> None:
    """The common look: a light grid, and the legend (where something is labelled) at the common size."""
    ax.grid(alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=LEGEND_SIZE, title_fontsize=LEGEND_SIZE, **legend_options)


def steps_axis(ax) -> None:
    """Gradient steps on the x axis as 50k, 1.5M: full numbers (200000) run into each other under the ticks."""
    from matplotlib.ticker import FuncFormatter

    short = lambda x, _: f"{x / 1e6:g}M" if abs(x) >= 1e6 else f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"  # noqa: E731
    ax.xaxis.set_major_formatter(FuncFormatter(short))


def figure_format(path: str | Path, flag: str = "--out") -> str:
    """The format a figure at `path` is written in, from its suffix; a UserError for another suffix, or for an
    existing file that is not a figure matplotlib wrote in that format (a photo, a scan, another program's
    figure: someone else's, never replaced)."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise UserError(f"{flag} {path}: a figure is written as {', '.join(FORMATS)} (by its suffix), not {suffix or 'no suffix'}")
    kind, magic = FORMATS[suffix]
    refuse_foreign(path, lambda p: begins_with(p, magic) and MADE_BY in p.read_bytes().lower(), f"a {kind.upper()} figure matplotlib wrote", flag)
    return kind


def save_figure(fig, path: str | Path) -> Path:
    """Write `fig` in its suffix's format (figure_format) through a temp file and close it."""
    path = Path(path)
    try:
        kind = figure_format(path)
        with atomic_path(path) as tmp:  # a filesystem error: a UserError naming `path`
            fig.savefig(tmp, format=kind, dpi=120, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    return path

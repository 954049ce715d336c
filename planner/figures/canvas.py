"""One way to make and save a figure: matplotlib's object API on the Agg canvas (no pyplot state,
no display needed), written whole or not at all as a PNG.

Every figure module draws on a :func:`figure` and saves it with :func:`save_png`.
"""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from planner.core.atomic import atomic_write_bytes


def figure(figsize: tuple[float, float], dpi: float = 100, **kw) -> Figure:
    """A new Figure (inches) on its own Agg canvas; ``kw`` go to Figure (e.g. layout='constrained')."""
    fig = Figure(figsize=figsize, dpi=dpi, **kw)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: str | Path, dpi: float | None = None, tight: bool = False) -> Path:
    """Render ``fig`` to PNG at ``dpi`` (default the figure's) and write it atomically; returns the path.
    ``tight`` crops the page to the drawn content. No 'Software' stamp, so equal figures give equal files."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi or fig.dpi, bbox_inches="tight" if tight else None,
                metadata={"Software": None})
    return atomic_write_bytes(path, buf.getvalue())

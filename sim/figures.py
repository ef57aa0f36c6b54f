"""The batch simulator's figures: matplotlib off-screen, imported only by a command that draws,
and PNGs written with light compression."""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

PNG_COMPRESS_LEVEL = 1
"""zlib level of the PNGs. The plots are mostly flat colour, so level 1 gives files within
about 10 % of matplotlib's default (6) and writes them in far less time: on the paper
sweep's five figures, their whole drawing went from about 3.2 s to 2.1 s."""


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend: no display is needed (a laptop on a boat, CI)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def set_margins(fig: Any, left: float, right: float, bottom: float, top: float,
                wgap: float = 0.0, hgap: float = 0.0) -> None:
    """Place ``fig``'s grid of axes with margins and gaps between axes in inches.

    Why not ``tight_layout``: it measures every text's extent to find the same margins
    again. The sweep's five figures took 2.68 s of CPU with it and 1.63 s with no layout
    step at all (medians of five rounds in one process). A figure whose texts are of fixed
    size and format (the paper's figures: fixed fonts, titles and ticks) has fixed margins,
    set here once."""
    width, height = fig.get_size_inches()
    grid = fig.axes[0].get_gridspec()
    rows, cols = grid.nrows, grid.ncols
    ax_w = (width - left - right - (cols - 1) * wgap) / cols
    ax_h = (height - bottom - top - (rows - 1) * hgap) / rows
    fig.subplots_adjust(left=left / width, right=1 - right / width, bottom=bottom / height,
                        top=1 - top / height, wspace=wgap / ax_w, hspace=hgap / ax_h)


def save_png(fig: Any, path: Path, dpi: int = 110, **savefig: Any) -> Path:
    """Write ``fig`` to ``path`` as PNG and close it."""
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL}, **savefig)
    pyplot().close(fig)
    return path


Figure = tuple[Callable[..., Path], tuple]
"""A figure to draw: a function that draws and saves it, returning the file, and its
arguments (picklable)."""


def _draw(figure: Figure) -> Path:
    fn, args = figure
    return fn(*args)


def draw_all(figures: Sequence[Figure], workers: int = 1) -> list[Path]:
    """Draw ``figures``, in ``workers`` processes at once when there are several; their files in
    the order given.

    Why: a sweep's figures are independent and each takes 0.4-0.9 s of CPU (the paper's study:
    five, about 3.2 s in all), while the sweep's cores sit idle at its end. The workers are
    forked once matplotlib is imported here, so that none imports it again; an exception in one
    figure is raised here, as in a plain loop."""
    if workers <= 1 or len(figures) <= 1:
        return [_draw(f) for f in figures]
    pyplot()
    with ProcessPoolExecutor(max_workers=min(workers, len(figures)),
                             mp_context=multiprocessing.get_context("fork")) as pool:
        return list(pool.map(_draw, figures))

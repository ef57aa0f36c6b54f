"""The batch simulator's figures: matplotlib off-screen, imported only by a command that draws,
and PNGs written with light compression."""

from __future__ import annotations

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


def save_png(fig: Any, path: Path, dpi: int = 110, **savefig: Any) -> Path:
    """Write ``fig`` to ``path`` as PNG and close it."""
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL}, **savefig)
    pyplot().close(fig)
    return path

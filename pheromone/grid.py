"""Algorithm 1: map an area of interest (AOI) of any shape into the pheromone matrix.

The grid is indexed ``[i, j]`` with ``i`` along x (east) and ``j`` along y (north), as the
paper's ``p_{i,j}`` with centre ``(x_c(i), y_c(j))`` (eq. 9-12). Indices here are 0-based.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.geometry.base import BaseGeometry
from shapely.validation import explain_validity

from pheromone.errors import InvalidGrid

#: The eight neighbour offsets and the centre, in the row-major order of P_local (eq. 36):
#: index k is offset (k // 3 - 1, k % 3 - 1); the centre is index 4.
NEIGHBOUR_OFFSETS = np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)], dtype=np.int64)
CENTRE = 4


@dataclass(frozen=True, eq=False)
class Grid:
    """The expanded, scattered MBR ``D`` of Algorithm 1 and its initial pheromone matrix.

    :param origin_x_m: ``X'_MIN``, west edge of the expanded rectangle, metres.
    :param origin_y_m: ``Y'_MIN``, south edge of the expanded rectangle, metres.
    :param cell_m: edge of one square cell, metres.
    :param accessible: ``(m, n)`` bool, True where the cell centre lies inside the AOI.
    """

    origin_x_m: float
    origin_y_m: float
    cell_m: float
    accessible: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        self.accessible.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.accessible.shape  # type: ignore[return-value]

    @property
    def size(self) -> int:
        return int(self.accessible.size)

    @property
    def interior_cells(self) -> int:
        return int(self.accessible.sum())

    def initial_map(self) -> np.ndarray:
        """Step 6 of Algorithm 1 (as the text states it; the printed cases are swapped):
        0 where the cell centre is inside the AOI, +inf outside."""
        return np.where(self.accessible, 0.0, np.inf)

    def centre_of(self, i, j) -> tuple[np.ndarray, np.ndarray]:
        """Cell centre ``(x_c(i), y_c(j))`` of eq. 9-10, metres."""
        i = np.asarray(i)
        j = np.asarray(j)
        return (
            self.origin_x_m + (i + 0.5) * self.cell_m,
            self.origin_y_m + (j + 0.5) * self.cell_m,
        )

    def cell_of(self, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
        """The cell ``D_{i,j}`` (eq. 6-8) that contains a point; raises if it is off the grid."""
        i = np.floor((np.asarray(x_m, dtype=float) - self.origin_x_m) / self.cell_m).astype(np.int64)
        j = np.floor((np.asarray(y_m, dtype=float) - self.origin_y_m) / self.cell_m).astype(np.int64)
        m, n = self.shape
        if np.any((i < 0) | (i >= m) | (j < 0) | (j >= n)):
            raise InvalidGrid("position", (x_m, y_m), "outside the grid of the area of interest")
        return i, j

    def is_accessible(self, i, j) -> np.ndarray:
        """True where (i, j) is on the grid and its centre lies inside the AOI."""
        i, j = np.broadcast_arrays(np.asarray(i), np.asarray(j))
        m, n = self.shape
        on_grid = (i >= 0) & (i < m) & (j >= 0) & (j < n)
        return on_grid & self.accessible[np.clip(i, 0, m - 1), np.clip(j, 0, n - 1)]

    def flat(self, i, j) -> np.ndarray:
        return np.asarray(i) * self.shape[1] + np.asarray(j)

    def unflat(self, c) -> tuple[np.ndarray, np.ndarray]:
        return np.divmod(np.asarray(c), self.shape[1])

    def require_accessible(self, name: str, x_m: float, y_m: float) -> tuple[int, int]:
        """The cell of a named position (a node, a start point); raises if it is not in the AOI."""
        try:
            i, j = self.cell_of(x_m, y_m)
        except InvalidGrid:
            raise InvalidGrid(name, (x_m, y_m), "outside the area of interest") from None
        if not self.accessible[i, j]:
            raise InvalidGrid(name, (x_m, y_m), "outside the area of interest")
        return int(i), int(j)


def grid_from_polygon(aoi: BaseGeometry, cell_m: float, margin_m: float | None = None) -> Grid:
    """Algorithm 1 for an AOI polygon (holes allowed: an island is inaccessible).

    The MBR (steps 1-2) is expanded by ``Delta`` on each side (steps 3-4), the smallest value
    at or above ``margin_m`` (default one cell) that makes the expanded width a whole number
    of cells. Eq. 17-18 (``Delta > (X_MAX - X_MIN) / (2m - 2)``) is then ``Delta > cell_m / 2``,
    which guarantees the border condition of eq. 13-16: every edge cell is at +inf.
    """
    if not isinstance(cell_m, numbers.Real) or isinstance(cell_m, bool) or not (
        math.isfinite(cell_m) and cell_m > 0
    ):
        raise InvalidGrid("cell_m", cell_m, "must be a positive number of metres")
    if aoi is None or aoi.is_empty:
        raise InvalidGrid("aoi", "empty", "the area of interest is empty")
    if aoi.geom_type not in ("Polygon", "MultiPolygon"):
        raise InvalidGrid("aoi", aoi.geom_type, "must be a polygon")
    if not aoi.is_valid:
        raise InvalidGrid("aoi", aoi.wkt[:60], f"invalid polygon: {explain_validity(aoi)}")
    if aoi.area <= 0:
        raise InvalidGrid("aoi", aoi.wkt[:60], "the area of interest has no area")
    x_min, y_min, x_max, y_max = aoi.bounds
    width, height = x_max - x_min, y_max - y_min
    if cell_m > min(width, height):
        raise InvalidGrid(
            "cell_m", cell_m, f"larger than the area of interest ({width:g} x {height:g} m)"
        )
    margin = cell_m if margin_m is None else margin_m
    if not math.isfinite(margin) or margin <= cell_m / 2:
        raise InvalidGrid(
            "margin_m", margin_m, f"must exceed half a cell ({cell_m / 2} m), eq. 17-18"
        )
    # Whole cells covering the MBR plus the margin (the tolerance keeps float noise from adding
    # a cell), and always more than width / cell + 1, so that Delta > cell / 2 strictly.
    m = max(math.ceil((width + 2 * margin) / cell_m - 1e-9), math.ceil(width / cell_m + 1 + 1e-6))
    n = max(math.ceil((height + 2 * margin) / cell_m - 1e-9), math.ceil(height / cell_m + 1 + 1e-6))
    dx = (m * cell_m - width) / 2
    dy = (n * cell_m - height) / 2
    x0, y0 = x_min - dx, y_min - dy
    xs = x0 + (np.arange(m) + 0.5) * cell_m
    ys = y0 + (np.arange(n) + 0.5) * cell_m
    xx, yy = np.meshgrid(xs, ys, indexing="ij")
    shapely.prepare(aoi)
    accessible = shapely.contains_xy(aoi, xx, yy)
    if not accessible.any():
        raise InvalidGrid("cell_m", cell_m, "no cell centre falls inside the area of interest")
    return Grid(origin_x_m=x0, origin_y_m=y0, cell_m=float(cell_m), accessible=accessible)


def rectangle_grid(width_cells: int, height_cells: int, cell_m: float = 1.0) -> Grid:
    """A W x H interior of cells surrounded by a one-cell +inf border (Algorithm 1 on a
    rectangle, the paper's Section 6.1 setting); interior cell (a, b) is grid cell (a+1, b+1)."""
    for name, v in (("width_cells", width_cells), ("height_cells", height_cells)):
        if not isinstance(v, int) or v < 1:
            raise InvalidGrid(name, v, "must be a positive whole number of cells")
    aoi: Polygon = box(0.0, 0.0, width_cells * cell_m, height_cells * cell_m)
    return grid_from_polygon(aoi, cell_m, margin_m=cell_m)


def lattice_nodes(width_cells: int, height_cells: int, count: int) -> np.ndarray:
    """Node cells of a uniform sqrt(K) x sqrt(K) lattice, as grid indices ``(K, 2)``.

    Node (a, b) sits in interior cell (floor(W/s*a + W/(2s)), floor(H/s*b + H/(2s))),
    s = sqrt(K) (docs/SPEC.md, simulation semantics 2); +1 for the border.
    """
    if not isinstance(count, numbers.Integral) or count < 1 or math.isqrt(count) ** 2 != count:
        raise InvalidGrid("nodes", count, "must be a perfect square (a sqrt(K) x sqrt(K) lattice)")
    s = math.isqrt(count)
    if s > min(width_cells, height_cells):
        raise InvalidGrid("nodes", count, "more lattice rows than cells")
    cells = [
        (
            math.floor(width_cells / s * a + width_cells / (2 * s)) + 1,
            math.floor(height_cells / s * b + height_cells / (2 * s)) + 1,
        )
        for a in range(s)
        for b in range(s)
    ]
    return np.array(cells, dtype=np.int64)

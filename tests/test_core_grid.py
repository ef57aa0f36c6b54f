"""Algorithm 1 (pheromone.grid): AOI of any shape -> pheromone matrix with a +inf border."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon, box

from pheromone.errors import InvalidGrid
from pheromone.grid import (
    CENTRE,
    NEIGHBOUR_OFFSETS,
    Grid,
    grid_from_polygon,
    lattice_nodes,
    rectangle_grid,
)

PROPERTY = settings(max_examples=150, deadline=None, derandomize=True)


def centres_inside(grid: Grid, aoi) -> np.ndarray:
    """Reference for step 6: True where the cell centre is strictly inside the AOI."""
    m, n = grid.shape
    ii, jj = np.meshgrid(np.arange(m), np.arange(n), indexing="ij")
    x, y = grid.centre_of(ii, jj)
    return shapely.contains(aoi, shapely.points(x, y))


def assert_border_inf(grid: Grid) -> None:
    """Eq. 13-16: every cell of the first/last row and column is +inf."""
    p = grid.initial_map()
    for edge in (p[0, :], p[-1, :], p[:, 0], p[:, -1]):
        assert np.all(np.isinf(edge)), edge


# --- concave and holed AOIs ----------------------------------------------------------------


def test_l_shaped_aoi_marks_the_missing_corner_inaccessible():
    aoi = Polygon([(0, 0), (100, 0), (100, 40), (40, 40), (40, 100), (0, 100)])
    grid = grid_from_polygon(aoi, 10.0, 10.0)
    assert grid.shape == (12, 12)
    # 4 x 10 cells in the west arm plus 6 x 4 in the south arm.
    assert grid.interior_cells == 64
    np.testing.assert_array_equal(grid.accessible, centres_inside(grid, aoi))
    p = grid.initial_map()
    # The cut-out north-east corner (x 40..100, y 40..100) is inaccessible ...
    assert np.all(np.isinf(p[5:11, 5:11]))
    # ... both arms are open.
    assert np.all(p[1:5, 1:11] == 0)
    assert np.all(p[1:11, 1:5] == 0)
    assert_border_inf(grid)


def test_u_shaped_aoi_keeps_the_notch_inaccessible():
    aoi = Polygon([(0, 0), (90, 0), (90, 90), (60, 90), (60, 30), (30, 30), (30, 90), (0, 90)])
    grid = grid_from_polygon(aoi, 10.0, 10.0)
    assert grid.shape == (11, 11)
    np.testing.assert_array_equal(grid.accessible, centres_inside(grid, aoi))
    p = grid.initial_map()
    # Grid cell i covers x in [10 (i - 1), 10 i): the notch x 30..60, y 30..90 is i, j = 4..6, 4..9.
    assert np.all(np.isinf(p[4:7, 4:10]))
    assert np.all(p[1:4, 1:10] == 0)  # west arm
    assert np.all(p[7:10, 1:10] == 0)  # east arm
    assert np.all(p[1:10, 1:4] == 0)  # base
    assert grid.interior_cells == 81 - 18
    assert_border_inf(grid)


def test_island_in_the_aoi_is_inaccessible():
    aoi = Polygon(
        [(0, 0), (100, 0), (100, 100), (0, 100)], [[(30, 30), (70, 30), (70, 70), (30, 70)]]
    )
    grid = grid_from_polygon(aoi, 10.0, 10.0)
    p = grid.initial_map()
    # Centres 35, 45, 55, 65 fall in the hole: grid cells 4..7 on both axes.
    assert np.all(np.isinf(p[4:8, 4:8]))
    assert grid.interior_cells == 100 - 16
    for i in range(12):
        for j in range(12):
            x, y = grid.centre_of(i, j)
            if 30 < x < 70 and 30 < y < 70:
                assert np.isinf(p[i, j])
    np.testing.assert_array_equal(grid.accessible, centres_inside(grid, aoi))
    assert_border_inf(grid)


def test_multipolygon_aoi_maps_both_parts():
    aoi = box(0, 0, 30, 30).union(box(60, 0, 90, 30))
    grid = grid_from_polygon(aoi, 10.0, 10.0)
    assert grid.interior_cells == 18
    np.testing.assert_array_equal(grid.accessible, centres_inside(grid, aoi))
    assert_border_inf(grid)


# --- the paper's cases -----------------------------------------------------------------------


def test_lake_case_150m_square_30m_cells_30m_margin():
    """Section 6.2: a 150 x 150 m AOI in 30 m cells with a 30 m border -> 5 x 5 AOI cells."""
    aoi = box(0, 0, 150, 150)
    grid = grid_from_polygon(aoi, 30.0, 30.0)
    assert grid.shape == (7, 7)
    assert grid.interior_cells == 25
    assert grid.accessible[1:6, 1:6].all()
    assert (grid.origin_x_m, grid.origin_y_m) == (-30.0, -30.0)
    assert grid.cell_m == 30.0
    x, y = grid.centre_of(np.arange(7), np.arange(7))
    np.testing.assert_allclose(x, [-15, 15, 45, 75, 105, 135, 165])
    np.testing.assert_allclose(y, [-15, 15, 45, 75, 105, 135, 165])
    assert_border_inf(grid)


def test_rectangle_grid_200_is_202_with_200_interior():
    grid = rectangle_grid(200, 200)
    assert grid.shape == (202, 202)
    assert grid.size == 202 * 202
    assert grid.interior_cells == 200 * 200
    assert grid.accessible[1:-1, 1:-1].all()
    assert_border_inf(grid)
    p = grid.initial_map()
    assert p.dtype == np.float64
    assert np.all(p[1:-1, 1:-1] == 0)


def test_rectangle_grid_non_square_and_scaled():
    grid = rectangle_grid(7, 3, cell_m=2.5)
    assert grid.shape == (9, 5)
    assert grid.interior_cells == 21
    assert grid.cell_m == 2.5
    # Interior cell (a, b) is grid cell (a + 1, b + 1), centred at ((a + 0.5) c, (b + 0.5) c).
    x, y = grid.centre_of(1, 1)
    assert (float(x), float(y)) == pytest.approx((1.25, 1.25))
    assert_border_inf(grid)


def test_lattice_nodes_paper_default():
    cells = lattice_nodes(200, 200, 16)
    assert cells.shape == (16, 2)
    assert cells.dtype == np.int64
    expected = {(a, b) for a in (26, 76, 126, 176) for b in (26, 76, 126, 176)}
    assert {tuple(int(v) for v in c) for c in cells} == expected
    grid = rectangle_grid(200, 200)
    assert grid.is_accessible(cells[:, 0], cells[:, 1]).all()


def test_lattice_nodes_single_node_and_non_square_area():
    np.testing.assert_array_equal(lattice_nodes(200, 200, 1), [[101, 101]])
    # s = 2 on a 100 x 50 interior: floor(50 a + 25) + 1, floor(25 b + 12.5) + 1.
    cells = {tuple(int(v) for v in c) for c in lattice_nodes(100, 50, 4)}
    assert cells == {(26, 13), (26, 38), (76, 13), (76, 38)}


@pytest.mark.parametrize("count", [2, 3, 5, 15, 17])
def test_lattice_nodes_rejects_non_square_count(count):
    with pytest.raises(InvalidGrid) as err:
        lattice_nodes(200, 200, count)
    assert err.value.field == "nodes"


def test_lattice_nodes_rejects_zero_and_too_many():
    with pytest.raises(InvalidGrid) as err:
        lattice_nodes(200, 200, 0)
    assert err.value.field == "nodes"
    with pytest.raises(InvalidGrid) as err:
        lattice_nodes(3, 3, 16)
    assert err.value.field == "nodes"


def test_lattice_nodes_rejects_negative_count_with_invalid_grid():
    with pytest.raises(InvalidGrid) as err:
        lattice_nodes(200, 200, -4)
    assert err.value.field == "nodes"


# --- invalid inputs --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "aoi",
    [
        Polygon([(0, 0), (10, 10), (10, 0), (0, 10)]),  # bow-tie, self-intersecting
        Polygon(),  # empty
        LineString([(0, 0), (10, 10)]),  # not a polygon
        None,
    ],
    ids=["bow-tie", "empty", "linestring", "none"],
)
def test_invalid_aoi_names_the_aoi(aoi):
    with pytest.raises(InvalidGrid) as err:
        grid_from_polygon(aoi, 1.0)
    assert err.value.field == "aoi"
    assert str(err.value).startswith("aoi=")


@pytest.mark.parametrize("cell_m", [0.0, -1.0, math.nan, math.inf, -math.inf, "1", None])
def test_invalid_cell_size_names_cell_m(cell_m):
    with pytest.raises(InvalidGrid) as err:
        grid_from_polygon(box(0, 0, 10, 10), cell_m)
    assert err.value.field == "cell_m"


def test_cell_larger_than_the_aoi_names_cell_m():
    with pytest.raises(InvalidGrid) as err:
        grid_from_polygon(box(0, 0, 100, 20), 25.0)
    assert err.value.field == "cell_m"
    assert "larger" in err.value.reason


@pytest.mark.parametrize("margin_m", [0.5, 0.25, 0.0, -1.0, math.nan, math.inf])
def test_margin_at_or_below_half_a_cell_names_margin_m(margin_m):
    with pytest.raises(InvalidGrid) as err:
        grid_from_polygon(box(0, 0, 10, 10), 1.0, margin_m)
    assert err.value.field == "margin_m"


@pytest.mark.parametrize(
    ("w", "h", "field"),
    [
        (0, 5, "width_cells"),
        (5, 0, "height_cells"),
        (-3, 5, "width_cells"),
        (5, 2.0, "height_cells"),
    ],
)
def test_rectangle_grid_rejects_non_positive_or_fractional_sizes(w, h, field):
    with pytest.raises(InvalidGrid) as err:
        rectangle_grid(w, h)
    assert err.value.field == field


@pytest.mark.parametrize("cell_m", [np.int64(10), np.float32(10.0)], ids=["int64", "float32"])
def test_numpy_scalar_cell_size_is_accepted(cell_m):
    grid = grid_from_polygon(box(0, 0, 100, 100), cell_m)
    assert grid.shape == (12, 12)


# --- positions -------------------------------------------------------------------------------


@PROPERTY
@given(
    w=st.integers(1, 40),
    h=st.integers(1, 40),
    cell=st.sampled_from([0.5, 1.0, 3.0, 30.0]),
    data=st.data(),
)
def test_cell_of_and_centre_of_round_trip(w, h, cell, data):
    grid = rectangle_grid(w, h, cell)
    m, n = grid.shape
    i = data.draw(st.integers(0, m - 1))
    j = data.draw(st.integers(0, n - 1))
    x, y = grid.centre_of(i, j)
    assert tuple(int(v) for v in grid.cell_of(x, y)) == (i, j)
    # Any point inside the cell (not on its upper edges) maps back to it.
    fx = data.draw(st.floats(0, 0.999))
    fy = data.draw(st.floats(0, 0.999))
    px = grid.origin_x_m + (i + fx) * cell
    py = grid.origin_y_m + (j + fy) * cell
    assert tuple(int(v) for v in grid.cell_of(px, py)) == (i, j)
    assert tuple(int(v) for v in grid.unflat(grid.flat(i, j))) == (i, j)
    assert bool(grid.is_accessible(i, j)) == (1 <= i <= w and 1 <= j <= h)


def test_cell_of_is_vectorised_and_rejects_points_off_the_grid():
    grid = rectangle_grid(10, 10)
    i, j = grid.cell_of(np.array([0.5, 9.5]), np.array([0.5, 3.2]))
    np.testing.assert_array_equal(i, [1, 10])
    np.testing.assert_array_equal(j, [1, 4])
    for x, y in [(-1.01, 0), (0, 11.0), (11.0, 5), (math.nan, 5)]:
        with np.errstate(invalid="ignore"), pytest.raises(InvalidGrid) as err:
            grid.cell_of(x, y)
        assert err.value.field == "position"


def test_is_accessible_off_grid_is_false():
    grid = rectangle_grid(4, 4)
    got = grid.is_accessible(np.array([-1, 0, 1, 4, 5, 6]), np.array([1, 1, 1, 4, 1, 1]))
    np.testing.assert_array_equal(got, [False, False, True, True, False, False])


def test_require_accessible_names_the_position():
    aoi = Polygon(
        [(0, 0), (100, 0), (100, 100), (0, 100)], [[(30, 30), (70, 30), (70, 70), (30, 70)]]
    )
    grid = grid_from_polygon(aoi, 10.0)
    assert grid.require_accessible("nodes[a]", 15.0, 15.0) == (2, 2)
    assert all(isinstance(v, int) for v in grid.require_accessible("nodes[a]", 15.0, 15.0))
    for x, y in [(500.0, 5.0), (-5.0, 50.0), (50.0, 50.0)]:  # off grid, border, island
        with pytest.raises(InvalidGrid) as err:
            grid.require_accessible("nodes[b]", x, y)
        assert err.value.field == "nodes[b]"
        assert err.value.value == (x, y)


def test_grid_is_immutable_and_initial_map_is_a_copy():
    grid = rectangle_grid(3, 3)
    with pytest.raises(ValueError):
        grid.accessible[1, 1] = False
    p = grid.initial_map()
    p[1, 1] = 7.0
    assert grid.initial_map()[1, 1] == 0.0


def test_neighbour_offsets_are_row_major_with_centre_at_4():
    assert NEIGHBOUR_OFFSETS.shape == (9, 2)
    for k, (a, b) in enumerate(NEIGHBOUR_OFFSETS):
        assert (a, b) == (k // 3 - 1, k % 3 - 1)
    assert tuple(NEIGHBOUR_OFFSETS[CENTRE]) == (0, 0)


# --- the border condition of eq. 13-18 as a property ----------------------------------------


def star_polygon(draw) -> Polygon:
    """A random simple polygon: radii at sorted angles about a centre (always star-shaped)."""
    k = draw(st.integers(3, 12))
    angles = sorted(draw(st.lists(st.floats(0, 2 * math.pi, exclude_max=True),
                                  min_size=k, max_size=k, unique=True)))
    radii = draw(st.lists(st.floats(5, 200), min_size=k, max_size=k))
    cx = draw(st.floats(-1e4, 1e4))
    cy = draw(st.floats(-1e4, 1e4))
    pts = [(cx + r * math.cos(a), cy + r * math.sin(a)) for a, r in zip(angles, radii, strict=True)]
    return Polygon(pts)


@st.composite
def aois(draw):
    if draw(st.booleans()):
        x0 = draw(st.floats(-1e5, 1e5))
        y0 = draw(st.floats(-1e5, 1e5))
        return box(x0, y0, x0 + draw(st.floats(1, 500)), y0 + draw(st.floats(1, 500)))
    return star_polygon(draw)


@PROPERTY
@given(aoi=aois(), cell_share=st.floats(0.02, 1.0), margin_share=st.floats(0.500001, 3.0))
def test_border_condition_and_grid_covers_the_aoi(aoi, cell_share, margin_share):
    assume(aoi.is_valid and aoi.area > 1.0)
    x_min, y_min, x_max, y_max = aoi.bounds
    cell = cell_share * min(x_max - x_min, y_max - y_min)
    assume(cell > 1e-3)
    margin = margin_share * cell
    assume(margin > cell / 2)
    assume((x_max - x_min + 2 * margin) * (y_max - y_min + 2 * margin) / cell**2 < 40_000)
    try:
        grid = grid_from_polygon(aoi, cell, margin)
    except InvalidGrid as exc:
        # Only a thin polygon that no cell centre hits may be refused.
        assert exc.field == "cell_m"
        assert "no cell centre" in exc.reason
        return
    m, n = grid.shape
    assert grid.cell_m == cell  # cell size exact
    assert_border_inf(grid)
    # Eq. 15-16: the first/last centres lie beyond the MBR.
    x_first, y_first = grid.centre_of(0, 0)
    x_last, y_last = grid.centre_of(m - 1, n - 1)
    assert x_first < x_min and y_first < y_min
    assert x_last > x_max and y_last > y_max
    # The expanded rectangle D covers the AOI with at least the margin (up to rounding) and
    # less than one extra cell on each side.
    tol = 1e-6 * max(1.0, abs(x_min), abs(y_min), abs(x_max), abs(y_max))
    dx = x_min - grid.origin_x_m
    dy = y_min - grid.origin_y_m
    assert margin - tol <= dx < margin + cell / 2 + tol
    assert margin - tol <= dy < margin + cell / 2 + tol
    assert grid.origin_x_m + m * cell >= x_max + margin - tol
    assert grid.origin_y_m + n * cell >= y_max + margin - tol
    # Step 6 as the text says: 0 exactly where the centre is inside the AOI, +inf elsewhere.
    p = grid.initial_map()
    assert set(np.unique(p)) <= {0.0, math.inf}
    np.testing.assert_array_equal(p == 0, centres_inside(grid, aoi))


@pytest.mark.parametrize(
    ("side", "cell"),
    [(3.0, 0.3), (10.0, 1.0), (1.0, 0.1), (300.0, 30.0)],
)
def test_border_condition_holds_for_a_margin_just_above_half_a_cell(side, cell):
    margin = cell / 2 * (1 + 1e-10)
    assert margin > cell / 2
    grid = grid_from_polygon(box(0, 0, side, side), cell, margin)
    m, n = grid.shape
    assert_border_inf(grid)
    x_first, y_first = grid.centre_of(0, 0)
    x_last, y_last = grid.centre_of(m - 1, n - 1)
    assert x_first < 0 and y_first < 0
    assert x_last > side and y_last > side

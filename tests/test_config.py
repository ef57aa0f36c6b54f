"""The mission config (protocol.config) and the local metric frame (protocol.geo)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from pyproj import Geod
from shapely.geometry import Polygon

from pheromone.errors import InvalidGrid
from protocol.config import (
    ConfigError,
    MissionConfig,
    describe_validation_error,
    load_document,
    load_mission,
)
from protocol.geo import LocalFrame

PROPERTY = settings(max_examples=100, deadline=None, derandomize=True)

#: The float ball at the centre of Xiuhu Lake (Section 6.2).
LAKE_LON, LAKE_LAT = 123.653555, 41.934899
SQUARE = [(0.0, 0.0), (150.0, 0.0), (150.0, 150.0), (0.0, 150.0)]


def mission(**changes) -> dict:
    doc = {
        "mission": "lake",
        "aoi": SQUARE,
        "cell_m": 30.0,
        "margin_m": 30.0,
        "nodes": [{"id": "buoy", "x_m": 75.0, "y_m": 75.0}],
    }
    doc.update(changes)
    return {k: v for k, v in doc.items() if v is not None}


def config_error(doc: dict) -> str:
    with pytest.raises(ConfigError) as err:
        load_mission(doc)
    message = str(err.value)
    assert "\n" not in message
    return message


def geodesic_square(lon0: float, lat0: float, half_m: float) -> list[list[float]]:
    """A square ring of side 2 * half_m about (lon0, lat0), corners placed by the ellipsoid."""
    geod = Geod(ellps="WGS84")
    ring = []
    for az in (225.0, 135.0, 45.0, 315.0, 225.0):
        lon, lat, _ = geod.fwd(lon0, lat0, az, half_m * math.sqrt(2))
        ring.append([lon, lat])
    return ring


# --- a valid mission -------------------------------------------------------------------------


def test_lake_mission_loads_with_its_grid_and_node():
    cfg = load_mission(mission())
    assert isinstance(cfg, MissionConfig)
    assert cfg.grid.shape == (7, 7) and cfg.grid.interior_cells == 25
    np.testing.assert_array_equal(cfg.node_cells, [[3, 3]])
    assert cfg.frame is None  # local metres, no origin
    assert cfg.law == "global" and cfg.t_back == "dynamic"
    assert (cfg.t_back_params.t_back0, cfg.t_back_params.delta_t) == (50.0, 50.0)


def test_config_is_frozen():
    cfg = load_mission(mission())
    with pytest.raises(ValidationError):
        cfg.cell_m = 10.0  # type: ignore[misc]


def test_aoi_holes_make_islands_inaccessible():
    hole = [(60.0, 60.0), (90.0, 60.0), (90.0, 90.0), (60.0, 90.0)]
    cfg = load_mission(mission(aoi_holes=[hole], nodes=[{"id": "n", "x_m": 15, "y_m": 15}]))
    assert cfg.grid.interior_cells == 24
    assert not cfg.grid.accessible[3, 3]
    # A node on the island is refused, naming it.
    msg = config_error(mission(aoi_holes=[hole]))
    assert msg.startswith("nodes[buoy]=")


@pytest.mark.parametrize("t_back", [100.0, 100, math.inf, "dynamic"])
def test_t_back_accepts_steps_inf_and_dynamic(t_back):
    assert load_mission(mission(t_back=t_back)).t_back == t_back


@pytest.mark.parametrize("t_back", [0, -5.0, math.nan, "sometimes"])
def test_t_back_rejects_the_rest(t_back):
    assert config_error(mission(t_back=t_back)).startswith("t_back")


# --- rejected documents: one line, naming the field ------------------------------------------


def test_unknown_key_is_rejected_naming_it():
    msg = config_error(mission(cell_size=30.0))
    assert msg.startswith("cell_size=30.0")
    assert "Extra inputs are not permitted" in msg


def test_unknown_nested_key_is_rejected_naming_its_path():
    msg = config_error(mission(nodes=[{"id": "buoy", "x_m": 75, "y_m": 75, "depth_m": 3}]))
    assert msg.startswith("nodes.0.depth_m=3")


def test_describe_validation_error_is_one_line_naming_the_first_field():
    with pytest.raises(ValidationError) as err:
        MissionConfig.model_validate(mission(law="greedy", bogus=1))
    line = describe_validation_error(err.value)
    assert "\n" not in line
    assert line.split("=")[0] in {"law", "bogus"}


def test_both_aoi_and_aoi_geojson_is_an_error():
    gj = {"type": "Polygon", "coordinates": [geodesic_square(LAKE_LON, LAKE_LAT, 75)]}
    msg = config_error(mission(aoi_geojson=gj))
    assert msg.startswith("config={...}: ")  # a whole-document error, its input elided
    assert "exactly one of aoi" in msg


def test_neither_aoi_nor_aoi_geojson_is_an_error():
    doc = mission()
    del doc["aoi"]
    assert "exactly one of aoi" in config_error(doc)


def test_duplicate_node_ids_are_an_error():
    nodes = [{"id": "n1", "x_m": 15, "y_m": 15}, {"id": "n1", "x_m": 45, "y_m": 45}]
    msg = config_error(mission(nodes=nodes))
    assert "node ids must be unique" in msg and "n1" in msg


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"cell_m": 0.0}, "cell_m"),
        ({"cell_m": -1.0}, "cell_m"),
        ({"cell_m": math.nan}, "cell_m"),
        ({"cell_m": 500.0, "margin_m": None}, "cell_m"),  # larger than the AOI
        ({"margin_m": 15.0}, "margin_m"),  # not above half a cell
        ({"aoi": [(0, 0), (150, 150), (150, 0), (0, 150)]}, "aoi"),  # bow-tie
        ({"aoi": []}, "aoi"),
        ({"nodes": []}, "nodes"),
        ({"nodes": [{"id": "far", "x_m": 500.0, "y_m": 75.0}]}, "nodes[far]"),
        ({"nodes": [{"id": "edge", "x_m": -10.0, "y_m": 75.0}]}, "nodes[edge]"),  # border
        ({"nodes": [{"id": "bad id", "x_m": 75.0, "y_m": 75.0}]}, "nodes.0.id"),
        ({"mission": "a/b"}, "mission"),
        ({"law": "greedy"}, "law"),
        ({"gate_radius_m": 0.0}, "gate_radius_m"),
    ],
)
def test_bad_values_are_config_errors_naming_the_field(changes, field):
    msg = config_error(mission(**changes))
    assert msg.startswith(f"{field}="), msg


def test_check_raises_invalid_grid_for_a_node_outside():
    cfg = MissionConfig.model_validate(mission(nodes=[{"id": "far", "x_m": 1e4, "y_m": 0.0}]))
    with pytest.raises(InvalidGrid) as err:
        cfg.check()
    assert err.value.field == "nodes[far]"
    assert err.value.value == (1e4, 0.0)


def test_aoi_with_too_few_points_is_a_config_error():
    assert config_error(mission(aoi=[(0, 0), (150, 150)])).startswith("aoi=")


def test_geojson_outside_wgs84_is_a_config_error():
    ring = [[0, 95], [0.01, 95], [0.01, 95.01], [0, 95.01], [0, 95]]
    doc = mission(aoi=None, aoi_geojson={"type": "Polygon", "coordinates": [ring]})
    assert config_error(doc).startswith("aoi_geojson")


def test_aoi_holes_with_aoi_geojson_is_an_error():
    gj = {"type": "Polygon", "coordinates": [geodesic_square(LAKE_LON, LAKE_LAT, 75)]}
    hole = [(-15.0, -15.0), (15.0, -15.0), (15.0, 15.0), (-15.0, 15.0)]
    doc = mission(aoi=None, aoi_geojson=gj, aoi_holes=[hole],
                  nodes=[{"id": "n", "x_m": -45.0, "y_m": -45.0}])
    config_error(doc)


# --- files -----------------------------------------------------------------------------------


TOML = """
mission = "lake"
cell_m = 30.0
margin_m = 30.0
law = "local"
t_back = inf
aoi = [[0.0, 0.0], [150.0, 0.0], [150.0, 150.0], [0.0, 150.0]]

[[nodes]]
id = "buoy"
x_m = 75.0
y_m = 75.0
"""


def test_toml_document_loads(tmp_path):
    path = tmp_path / "mission.toml"
    path.write_text(TOML)
    cfg = load_mission(load_document(path))
    assert cfg.law == "local" and cfg.t_back == math.inf
    assert cfg.grid.interior_cells == 25
    assert [n.id for n in cfg.nodes] == ["buoy"]


def test_json_document_loads(tmp_path):
    path = tmp_path / "mission.json"
    path.write_text(json.dumps(mission()))
    assert load_mission(load_document(path)).grid.shape == (7, 7)


def test_bad_toml_names_the_path(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('cell_m = 30.0\nnodes = [\n  {id = "a"\n')
    with pytest.raises(ConfigError) as err:
        load_document(path)
    assert str(path) in str(err.value) and "TOML" in str(err.value).upper()


def test_bad_json_names_the_path(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ConfigError) as err:
        load_document(path)
    assert str(path) in str(err.value)


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "absent.toml"
    with pytest.raises(ConfigError) as err:
        load_document(path)
    assert str(path) in str(err.value)


def test_unknown_key_in_a_toml_file(tmp_path):
    path = tmp_path / "mission.toml"
    path.write_text("speed = 1.5\n" + TOML)
    with pytest.raises(ConfigError) as err:
        load_mission(load_document(path))
    assert str(err.value).startswith("speed=1.5")


def test_non_utf8_file_is_a_config_error_naming_the_path(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes('mission = "lac-\u00e9t\u00e9"\n'.encode("latin-1"))
    with pytest.raises(ConfigError) as err:
        load_document(path)
    assert str(path) in str(err.value)


# --- WGS84 AOI and the local frame -----------------------------------------------------------


@pytest.mark.parametrize("feature", [False, True])
def test_geojson_lake_square_matches_the_local_square(feature):
    ring = geodesic_square(LAKE_LON, LAKE_LAT, 75.0)
    geom = {"type": "Polygon", "coordinates": [ring]}
    gj = {"type": "Feature", "properties": {}, "geometry": geom} if feature else geom
    cfg = load_mission(mission(aoi=None, aoi_geojson=gj, nodes=[{"id": "b", "x_m": 0, "y_m": 0}]))
    local = load_mission(mission())
    area = cfg.aoi_polygon.area
    assert area == pytest.approx(local.aoi_polygon.area, rel=0.005)
    geodesic_area, _ = Geod(ellps="WGS84").geometry_area_perimeter(Polygon(ring))
    assert area == pytest.approx(abs(geodesic_area), rel=0.005)
    # Same grid as the square in local metres: 7 x 7 with a 5 x 5 interior; node in the middle.
    assert cfg.grid.shape == (7, 7) and cfg.grid.interior_cells == 25
    np.testing.assert_array_equal(cfg.node_cells, [[3, 3]])
    # The frame is centred on the AOI (its centroid), east is +x and north is +y.
    frame = cfg.frame
    assert frame is not None
    assert frame.origin_lon_deg == pytest.approx(LAKE_LON, abs=1e-6)
    assert frame.origin_lat_deg == pytest.approx(LAKE_LAT, abs=1e-6)
    x_min, y_min, x_max, y_max = cfg.aoi_polygon.bounds
    assert (x_min, y_min, x_max, y_max) == pytest.approx((-75, -75, 75, 75), abs=0.05)


def test_geojson_hole_is_projected_and_inaccessible():
    frame = LocalFrame(LAKE_LAT, LAKE_LON)

    def ring(points):
        return [list(frame.to_wgs84(x, y)) for x, y in points]

    outer = ring([(-75, -75), (75, -75), (75, 75), (-75, 75), (-75, -75)])
    hole = ring([(-15, -15), (15, -15), (15, 15), (-15, 15), (-15, -15)])
    gj = {"type": "Polygon", "coordinates": [outer, hole]}
    cfg = load_mission(mission(aoi=None, aoi_geojson=gj, nodes=[{"id": "b", "x_m": 45, "y_m": 45}]))
    assert cfg.grid.interior_cells == 24
    assert not cfg.grid.accessible[3, 3]
    assert cfg.aoi_polygon.area == pytest.approx(150 * 150 - 30 * 30, rel=0.005)


def test_geojson_must_be_a_polygon():
    gj = {"type": "LineString", "coordinates": [[LAKE_LON, LAKE_LAT], [LAKE_LON + 0.01, LAKE_LAT]]}
    assert config_error(mission(aoi=None, aoi_geojson=gj)).startswith("aoi_geojson=")


def test_explicit_origin_sets_the_frame():
    cfg = load_mission(mission(origin={"lat_deg": LAKE_LAT, "lon_deg": LAKE_LON}))
    assert cfg.frame == LocalFrame(LAKE_LAT, LAKE_LON)
    assert config_error(mission(origin={"lat_deg": 95.0, "lon_deg": 0.0})).startswith("origin.")


@settings(max_examples=40, deadline=None, derandomize=True)  # a LocalFrame takes ~40 ms
@given(
    lat=st.floats(-80, 80),
    lon=st.floats(-180, 180),
    east=st.floats(-20_000, 20_000),
    north=st.floats(-20_000, 20_000),
)
def test_local_frame_round_trips_below_a_millimetre(lat, lon, east, north):
    frame = LocalFrame(lat, lon)
    x0, y0 = frame.to_local(lon, lat)
    assert math.hypot(x0, y0) < 1e-3
    back = frame.to_local(*frame.to_wgs84(east, north))
    assert math.hypot(back[0] - east, back[1] - north) < 1e-3


def test_local_frame_axes_and_scale_near_the_lake():
    frame = LocalFrame(LAKE_LAT, LAKE_LON)
    geod = Geod(ellps="WGS84")
    lon, lat, _ = geod.fwd(LAKE_LON, LAKE_LAT, 90.0, 1000.0)  # 1 km due east
    x, y = frame.to_local(lon, lat)
    assert x == pytest.approx(1000.0, abs=0.05) and abs(y) < 0.5
    lon, lat, _ = geod.fwd(LAKE_LON, LAKE_LAT, 0.0, 1000.0)  # 1 km due north
    x, y = frame.to_local(lon, lat)
    assert abs(x) < 1e-6 and y == pytest.approx(1000.0, abs=0.05)
    xs, ys = frame.to_local(np.array([LAKE_LON, lon]), np.array([LAKE_LAT, lat]))
    assert np.shape(xs) == (2,)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(lat=st.floats(-80, 80), lon=st.floats(-180, 180))
def test_local_frame_is_the_operation_proj_derives_from_its_database(lat, lon):
    """The frame's pipelines (built without PROJ's database) give what PROJ's database
    derives between EPSG:4326 and the frame's CRS, bit for bit, both ways (but for an origin
    that PROJ's writer rounds to a multiple of 0.1 degree, within about 1e-9 of it)."""
    from pyproj import CRS, Transformer

    assume(all(x == round(x, 1) or abs(x - round(x, 1)) > 1e-8 for x in (lat, lon)))
    frame = LocalFrame(lat, lon)
    local = CRS.from_proj4(f"+proj=tmerc +lat_0={lat} +lon_0={lon} +k=1 +x_0=0 +y_0=0 "
                           "+ellps=WGS84 +units=m +no_defs")
    fwd = Transformer.from_crs("EPSG:4326", local, always_xy=True)
    inv = Transformer.from_crs(local, "EPSG:4326", always_xy=True)
    rng = np.random.default_rng(7)
    lons, lats = lon + rng.uniform(-0.2, 0.2, 200), lat + rng.uniform(-0.2, 0.2, 200)
    east, north = rng.uniform(-20_000, 20_000, 200), rng.uniform(-20_000, 20_000, 200)
    assert np.array_equal(frame.to_local(lons, lats), fwd.transform(lons, lats))
    assert np.array_equal(frame.to_wgs84(east, north), inv.transform(east, north))
    assert frame.to_local(lon, lat) == fwd.transform(lon, lat)  # scalars alike


@pytest.mark.parametrize(("lat", "lon"), [(90.0, 0.0), (-91.0, 0.0), (0.0, 181.0)])
def test_local_frame_rejects_an_origin_off_the_globe(lat, lon):
    with pytest.raises(ValueError, match="origin="):
        LocalFrame(lat, lon)


# --- paths by water: nodes and starts a robot reaches ----------------------------------------

ISLAND = [[[50.0, 50.0], [100.0, 50.0], [100.0, 100.0], [50.0, 100.0]]]
TWO_ROOMS = [(0.0, 0.0), (100.0, 0.0), (100.0, 48.0), (110.0, 48.0), (110.0, 0.0),
             (210.0, 0.0), (210.0, 100.0), (110.0, 100.0), (110.0, 52.0), (100.0, 52.0),
             (100.0, 100.0), (0.0, 100.0)]
"""Two squares joined by a strip 4 m wide: no centre of a 10 m cell lies in it."""


def test_a_node_on_an_island_is_refused_naming_it_and_the_hole():
    msg = config_error(mission(cell_m=10.0, margin_m=10.0, aoi_holes=ISLAND,
                               nodes=[{"id": "a", "x_m": 20.0, "y_m": 20.0},
                                      {"id": "isle", "x_m": 75.0, "y_m": 80.0}]))
    assert msg.startswith("nodes[isle]=(75.0, 80.0): inside hole 0 of the area of interest"), msg


def test_a_node_that_no_water_path_joins_to_the_others_is_refused_naming_it():
    two = [{"id": "west", "x_m": 50.0, "y_m": 50.0}, {"id": "east", "x_m": 160.0, "y_m": 50.0}]
    msg = config_error(mission(aoi=TWO_ROOMS, cell_m=10.0, margin_m=10.0, nodes=two))
    assert msg == ("nodes[east]=(160.0, 50.0): no water path joins it to nodes[west]: land "
                   "cuts it off"), msg
    joined = [[x, 40.0 if y == 48.0 else 60.0 if y == 52.0 else y] for x, y in TWO_ROOMS]
    assert load_mission(mission(aoi=joined, cell_m=10.0, margin_m=10.0, nodes=two))


def test_a_start_is_refused_on_land_and_where_no_node_is_reached_by_water():
    cfg = load_mission(mission(aoi=TWO_ROOMS, cell_m=10.0, margin_m=10.0, aoi_holes=[
        [[20.0, 20.0], [40.0, 20.0], [40.0, 40.0], [20.0, 40.0]]],
        nodes=[{"id": "west", "x_m": 50.0, "y_m": 50.0}]))
    assert cfg.start_cell("start", 80.0, 80.0) == tuple(int(v) for v in cfg.grid.cell_of(80, 80))
    for (x, y), why in [((30.0, 30.0), "inside hole 0"), ((500.0, 50.0), "outside the area"),
                        ((160.0, 50.0), "no node can be reached from it by water")]:
        with pytest.raises(InvalidGrid) as err:
            cfg.start_cell("start", x, y)
        assert err.value.field == "start" and why in err.value.reason

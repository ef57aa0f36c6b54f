"""Local metric frame for a mission: WGS84 longitude/latitude <-> east/north metres.

A transverse Mercator projection centred on the mission origin (scale 1 at the origin): over
the 10-100 km^2 of a mission its distortion stays far below a GPS fix's error. PROJ does the
geodesy; no hand-written trigonometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pyproj import Transformer


def tmerc_pipelines(origin_lat_deg: float, origin_lon_deg: float) -> tuple[str, str]:
    """The PROJ pipelines WGS84 longitude/latitude -> east/north metres and back: the
    operations PROJ's database derives from ``EPSG:4326`` to the CRS ``+proj=tmerc +lat_0
    +lon_0 +k=1 +x_0=0 +y_0=0 +ellps=WGS84`` and back (``always_xy``), written out.

    Why written out: a :class:`pyproj.Transformer` built from a pipeline asks PROJ's
    database nothing, where building the CRS and searching the operations between two CRSs
    read EPSG:4326 and the candidate operations from proj.db (SQLite) and keep what they
    built: about 3 MB resident for the process's life (bench/bench_field_memory.py). The
    origin is written with the 15 significant digits PROJ writes into the operation it
    derives, so that both give the same coordinates bit for bit (tests/test_config.py);
    PROJ's writer also rounds an origin within about 1e-9 degree (0.1 mm) of a multiple of
    0.1 degree to that multiple, which this frame does not.
    """
    tmerc = (f"+proj=tmerc +lat_0={origin_lat_deg:.15g} +lon_0={origin_lon_deg:.15g} "
             "+k=1 +x_0=0 +y_0=0 +ellps=WGS84")
    return (f"+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad +step {tmerc}",
            f"+proj=pipeline +step +inv {tmerc} +step +proj=unitconvert +xy_in=rad +xy_out=deg")


@dataclass(frozen=True)
class LocalFrame:
    """East/north metres about ``(origin_lat_deg, origin_lon_deg)``."""

    origin_lat_deg: float
    origin_lon_deg: float
    _fwd: Transformer = field(init=False, repr=False, compare=False)
    _inv: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 < self.origin_lat_deg < 90.0) or not (-180.0 <= self.origin_lon_deg <= 180.0):
            raise ValueError(
                f"origin=({self.origin_lat_deg}, {self.origin_lon_deg}): not a WGS84 latitude/longitude"
            )
        # PROJ (~10 MB resident) only for missions with a geographic origin.
        from pyproj import Transformer

        fwd, inv = tmerc_pipelines(self.origin_lat_deg, self.origin_lon_deg)
        object.__setattr__(self, "_fwd", Transformer.from_pipeline(fwd))
        object.__setattr__(self, "_inv", Transformer.from_pipeline(inv))

    def to_local(self, lon_deg, lat_deg):
        """(east_m, north_m) of WGS84 points (scalars or arrays)."""
        return self._fwd.transform(lon_deg, lat_deg)

    def to_wgs84(self, east_m, north_m):
        """(lon_deg, lat_deg) of local points (scalars or arrays)."""
        return self._inv.transform(east_m, north_m)

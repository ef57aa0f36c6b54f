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
        # PROJ (~11 MB resident) only for missions with a geographic origin.
        from pyproj import CRS, Transformer

        local = CRS.from_proj4(
            f"+proj=tmerc +lat_0={self.origin_lat_deg} +lon_0={self.origin_lon_deg} "
            "+k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m +no_defs"
        )
        object.__setattr__(self, "_fwd", Transformer.from_crs("EPSG:4326", local, always_xy=True))
        object.__setattr__(self, "_inv", Transformer.from_crs(local, "EPSG:4326", always_xy=True))

    def to_local(self, lon_deg, lat_deg):
        """(east_m, north_m) of WGS84 points (scalars or arrays)."""
        return self._fwd.transform(lon_deg, lat_deg)

    def to_wgs84(self, east_m, north_m):
        """(lon_deg, lat_deg) of local points (scalars or arrays)."""
        return self._inv.transform(east_m, north_m)

"""Local metric frame for a mission: WGS84 longitude/latitude <-> east/north metres.

A transverse Mercator projection centred on the mission origin (scale 1 at the origin), the
one PROJ computes for ``+proj=tmerc +lat_0 +lon_0 +k=1 +ellps=WGS84`` with its default
algorithm: Krüger's series in the third flattening n to order n^6 (Karney, "Transverse
Mercator with an accuracy of a few nanometers", J. Geodesy 85, 2011, eqs. 7, 11, 35-36),
exact to well under a millimetre within thousands of kilometres of the origin, and over the
10-100 km^2 of a mission far below a GPS fix's error. Written out here in numpy rather than
loaded from PROJ, which costs a field process about 15 MB resident (libproj, its database,
pyproj) for two formulas; tests/test_config.py checks it against PROJ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_A = 6378137.0
"""WGS84 semi-major axis, m."""
_F = 1 / 298.257223563
_N = _F / (2 - _F)
_E = math.sqrt(_F * (2 - _F))
_RECTIFYING_RADIUS = _A / (1 + _N) * (1 + _N**2 / 4 + _N**4 / 64 + _N**6 / 256)
"""Karney eq. 14: A, the radius of the rectifying sphere."""
_ALPHA = (  # Karney eq. 35: conformal -> rectifying (forward)
    _N / 2 - 2 * _N**2 / 3 + 5 * _N**3 / 16 + 41 * _N**4 / 180 - 127 * _N**5 / 288
    + 7891 * _N**6 / 37800,
    13 * _N**2 / 48 - 3 * _N**3 / 5 + 557 * _N**4 / 1440 + 281 * _N**5 / 630
    - 1983433 * _N**6 / 1935360,
    61 * _N**3 / 240 - 103 * _N**4 / 140 + 15061 * _N**5 / 26880 + 167603 * _N**6 / 181440,
    49561 * _N**4 / 161280 - 179 * _N**5 / 168 + 6601661 * _N**6 / 7257600,
    34729 * _N**5 / 80640 - 3418889 * _N**6 / 1995840,
    212378941 * _N**6 / 319334400,
)
_BETA = (  # Karney eq. 36: rectifying -> conformal (inverse)
    _N / 2 - 2 * _N**2 / 3 + 37 * _N**3 / 96 - _N**4 / 360 - 81 * _N**5 / 512
    + 96199 * _N**6 / 604800,
    _N**2 / 48 + _N**3 / 15 - 437 * _N**4 / 1440 + 46 * _N**5 / 105 - 1118711 * _N**6 / 3870720,
    17 * _N**3 / 480 - 37 * _N**4 / 840 - 209 * _N**5 / 4480 + 5569 * _N**6 / 90720,
    4397 * _N**4 / 161280 - 11 * _N**5 / 504 - 830251 * _N**6 / 7257600,
    4583 * _N**5 / 161280 - 108847 * _N**6 / 3991680,
    20648693 * _N**6 / 638668800,
)
_NEWTON_STEPS = 5
"""Iterations from the conformal to the geodetic latitude (Karney eq. 19-21): 2-3 reach
machine precision."""


def _conformal_tan(tau):
    """tan of the conformal latitude of the latitude whose tan is ``tau`` (Karney eq. 7)."""
    sigma = np.sinh(_E * np.arctanh(_E * tau / np.hypot(1.0, tau)))
    return tau * np.hypot(1.0, sigma) - sigma * np.hypot(1.0, tau)


def _geodetic_tan(tau_c):
    """The inverse of :func:`_conformal_tan`, by Newton's method (Karney eq. 19-21)."""
    tau = tau_c
    for _ in range(_NEWTON_STEPS):
        got = _conformal_tan(tau)
        tau = tau + (tau_c - got) * (1 + (1 - _E**2) * tau**2) / (
            (1 - _E**2) * np.hypot(1.0, got) * np.hypot(1.0, tau))
    return tau


def _rectifying(xi_c, eta_c, coefficients):
    """Krüger's series (Karney eq. 11 with ``_ALPHA``; eq. 11's inverse with -``_BETA``)."""
    xi, eta = xi_c, eta_c
    for j, c in enumerate(coefficients, start=1):
        xi = xi + c * np.sin(2 * j * xi_c) * np.cosh(2 * j * eta_c)
        eta = eta + c * np.cos(2 * j * xi_c) * np.sinh(2 * j * eta_c)
    return xi, eta


def _scalar_or_array(values, like):
    """Floats for scalar input, arrays otherwise."""
    return float(values) if np.ndim(like) == 0 else values


@dataclass(frozen=True)
class LocalFrame:
    """East/north metres about ``(origin_lat_deg, origin_lon_deg)``."""

    origin_lat_deg: float
    origin_lon_deg: float
    _xi0: float = field(init=False, repr=False, compare=False)
    """The origin's rectifying latitude (its northing / A)."""

    def __post_init__(self) -> None:
        if not (-90.0 < self.origin_lat_deg < 90.0) or not (-180.0 <= self.origin_lon_deg <= 180.0):
            raise ValueError(
                f"origin=({self.origin_lat_deg}, {self.origin_lon_deg}): not a WGS84 latitude/longitude"
            )
        chi0 = math.atan(float(_conformal_tan(math.tan(math.radians(self.origin_lat_deg)))))
        xi0, _ = _rectifying(chi0, 0.0, _ALPHA)
        object.__setattr__(self, "_xi0", float(xi0))

    def to_local(self, lon_deg, lat_deg):
        """(east_m, north_m) of WGS84 points (scalars or arrays)."""
        lam = np.radians(np.asarray(lon_deg, dtype=float) - self.origin_lon_deg)
        tau_c = _conformal_tan(np.tan(np.radians(np.asarray(lat_deg, dtype=float))))
        xi_c = np.arctan2(tau_c, np.cos(lam))  # Karney eq. 10
        eta_c = np.arcsinh(np.sin(lam) / np.hypot(tau_c, np.cos(lam)))
        xi, eta = _rectifying(xi_c, eta_c, _ALPHA)
        east = _RECTIFYING_RADIUS * eta
        north = _RECTIFYING_RADIUS * (xi - self._xi0)
        return _scalar_or_array(east, lon_deg), _scalar_or_array(north, lat_deg)

    def to_wgs84(self, east_m, north_m):
        """(lon_deg, lat_deg) of local points (scalars or arrays)."""
        xi = np.asarray(north_m, dtype=float) / _RECTIFYING_RADIUS + self._xi0
        eta = np.asarray(east_m, dtype=float) / _RECTIFYING_RADIUS
        xi_c, eta_c = _rectifying(xi, eta, tuple(-b for b in _BETA))
        tau_c = np.sin(xi_c) / np.hypot(np.sinh(eta_c), np.cos(xi_c))  # Karney eq. 18
        lam = np.arctan2(np.sinh(eta_c), np.cos(xi_c))
        lat = np.degrees(np.arctan(_geodetic_tan(tau_c)))
        lon = self.origin_lon_deg + np.degrees(lam)
        return _scalar_or_array(lon, east_m), _scalar_or_array(lat, north_m)

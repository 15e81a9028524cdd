"""Georeference: WGS84 latitude / longitude <-> UTM, and the frame that ties a run to UTM.

The UTM projection is the transverse Mercator of Krüger's series to the 6th order in the third
flattening ``n`` (Karney 2011, "Transverse Mercator with an accuracy of a few nanometers"): within
a zone (and well beyond) it is exact to well under a millimetre, as PROJ's default ``tmerc``.
Scale 0.9996 on the central meridian, false easting 500 km, false northing 10 000 km south of the
equator. Zones are the standard 6-degree ones (Norway / Svalbard exceptions not applied; a zone
can be forced).

A session's georeference (``source.georeference`` in the manifest) holds the UTM zone, an origin
(easting, northing, altitude) and ``T_utm_map``: the rigid transform taking map-frame points to
``(E - E0, N - N0, alt - alt0)`` (identity when the GPS gave the map frame; a fitted yaw and offset
when the poses came from odometry). :func:`map_from_utm` places aerial scans (LAS / LAZ in the same
UTM zone) under a run.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import ImporterError

__all__ = ["utm_zone", "latlon_to_utm", "utm_to_latlon", "fit_planar_rigid", "map_from_utm", "utm_from_map", "epsg_of"]

_A = 6378137.0
_F = 1 / 298.257223563
_K0 = 0.9996
_N = _F / (2 - _F)
_n = _N
# rectifying radius and the Krüger coefficients (Karney 2011, eqs. 14, 35, 36)
_RA = _A / (1 + _n) * (1 + _n**2 / 4 + _n**4 / 64 + _n**6 / 256)
_ALPHA = (
    _n / 2 - 2 * _n**2 / 3 + 5 * _n**3 / 16 + 41 * _n**4 / 180 - 127 * _n**5 / 288 + 7891 * _n**6 / 37800,
    13 * _n**2 / 48 - 3 * _n**3 / 5 + 557 * _n**4 / 1440 + 281 * _n**5 / 630 - 1983433 * _n**6 / 1935360,
    61 * _n**3 / 240 - 103 * _n**4 / 140 + 15061 * _n**5 / 26880 + 167603 * _n**6 / 181440,
    49561 * _n**4 / 161280 - 179 * _n**5 / 168 + 6601661 * _n**6 / 7257600,
    34729 * _n**5 / 80640 - 3418889 * _n**6 / 1995840,
    212378941 * _n**6 / 319334400,
)
_BETA = (
    _n / 2 - 2 * _n**2 / 3 + 37 * _n**3 / 96 - _n**4 / 360 - 81 * _n**5 / 512 + 96199 * _n**6 / 604800,
    _n**2 / 48 + _n**3 / 15 - 437 * _n**4 / 1440 + 46 * _n**5 / 105 - 1118711 * _n**6 / 3870720,
    17 * _n**3 / 480 - 37 * _n**4 / 840 - 209 * _n**5 / 4480 + 5569 * _n**6 / 90720,
    4397 * _n**4 / 161280 - 11 * _n**5 / 504 - 830251 * _n**6 / 7257600,
    4583 * _n**5 / 161280 - 108847 * _n**6 / 3991680,
    20648693 * _n**6 / 638668800,
)
_E = math.sqrt(_F * (2 - _F))  # first eccentricity


def utm_zone(lon_deg) -> int:
    """The standard 6-degree UTM zone (1 .. 60) of a longitude."""
    return int(np.floor((float(lon_deg) + 180.0) / 6.0) % 60) + 1


def epsg_of(zone: int, north: bool) -> int:
    """EPSG code of a WGS84 UTM zone (326zz north, 327zz south)."""
    return (32600 if north else 32700) + int(zone)


def latlon_to_utm(lat_deg, lon_deg, zone: int | None = None, north: bool | None = None):
    """WGS84 latitude / longitude [deg] -> UTM ``(easting, northing, zone, north)``.

    Args:
        lat_deg, lon_deg: scalars or ``(M,)`` arrays.
        zone: force a zone (default: that of the first longitude).
        north: force the hemisphere (default: that of the first latitude).
    """
    lat = np.radians(np.asarray(lat_deg, float))
    lon = np.asarray(lon_deg, float)
    if np.any(np.abs(np.degrees(lat)) > 84.5):
        raise ImporterError("latitude: expected |lat| <= 84.5 deg (UTM), found polar latitudes")
    z = utm_zone(np.ravel(lon)[0]) if zone is None else int(zone)
    hemi = bool(np.ravel(lat)[0] >= 0) if north is None else bool(north)
    lam = np.radians(lon - (6.0 * z - 183.0))
    # conformal latitude
    t = np.sinh(np.arctanh(np.sin(lat)) - _E * np.arctanh(_E * np.sin(lat)))
    xi_p = np.arctan2(t, np.cos(lam))
    eta_p = np.arcsinh(np.sin(lam) / np.sqrt(t**2 + np.cos(lam) ** 2))
    xi, eta = xi_p.copy(), eta_p.copy()
    for j, a in enumerate(_ALPHA, 1):
        xi = xi + a * np.sin(2 * j * xi_p) * np.cosh(2 * j * eta_p)
        eta = eta + a * np.cos(2 * j * xi_p) * np.sinh(2 * j * eta_p)
    E = 500000.0 + _K0 * _RA * eta
    N = _K0 * _RA * xi + (0.0 if hemi else 10000000.0)
    return E, N, z, hemi


def utm_to_latlon(easting, northing, zone: int, north: bool = True):
    """UTM -> WGS84 ``(lat_deg, lon_deg)`` (the inverse series, Karney 2011 eqs. 11, 36, 37)."""
    xi = (np.asarray(northing, float) - (0.0 if north else 10000000.0)) / (_K0 * _RA)
    eta = (np.asarray(easting, float) - 500000.0) / (_K0 * _RA)
    xi_p, eta_p = xi.copy(), eta.copy()
    for j, b in enumerate(_BETA, 1):
        xi_p = xi_p - b * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        eta_p = eta_p - b * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
    tau_p = np.sin(xi_p) / np.sqrt(np.sinh(eta_p) ** 2 + np.cos(xi_p) ** 2)
    lam = np.arctan2(np.sinh(eta_p), np.cos(xi_p))
    tau = tau_p.copy()  # Newton on tau' = tau sqrt(1 + s^2) - s tau ... (Karney eqs. 19-21)
    for _ in range(6):
        sig = np.sinh(_E * np.arctanh(_E * tau / np.sqrt(1 + tau**2)))
        tp = tau * np.sqrt(1 + sig**2) - sig * np.sqrt(1 + tau**2)
        dtau = (tau_p - tp) / np.sqrt(1 + tp**2) * (1 + (1 - _E**2) * tau**2) / ((1 - _E**2) * np.sqrt(1 + tau**2))
        tau = tau + dtau
    lat = np.degrees(np.arctan(tau))
    lon = np.degrees(lam) + (6.0 * int(zone) - 183.0)
    return lat, lon


def fit_planar_rigid(src_xy: np.ndarray, dst_xy: np.ndarray) -> tuple[float, np.ndarray, float]:
    """The yaw and offset ``(theta, t (2,), rms)`` minimising ``|R(theta) src + t - dst|^2``
    (2-D Kabsch / Umeyama without scale) over ``(M, 2)`` point pairs."""
    a = np.asarray(src_xy, float)
    b = np.asarray(dst_xy, float)
    ca, cb = a.mean(0), b.mean(0)
    A, B = a - ca, b - cb
    th = math.atan2(float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])), float(np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])))
    c, s = math.cos(th), math.sin(th)
    R = np.array([[c, -s], [s, c]])
    t = cb - R @ ca
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T + t - b) ** 2, 1))))
    return th, t, rms


def _T(georef: dict) -> np.ndarray:
    T = np.asarray(georef["T_utm_map"], float)
    if T.shape != (4, 4):
        raise ImporterError(f"georeference.T_utm_map: expected a 4 x 4 matrix, found shape {T.shape}")
    return T


def map_from_utm(georef: dict, easting, northing, alt) -> np.ndarray:
    """UTM points (same zone as the georeference) -> ``(M, 3)`` map-frame points of the run."""
    o = np.asarray(georef["origin_utm"], float)
    d = np.column_stack([np.asarray(easting, float) - o[0], np.asarray(northing, float) - o[1], np.asarray(alt, float) - o[2]])
    T = _T(georef)
    return (d - T[:3, 3]) @ T[:3, :3]


def utm_from_map(georef: dict, p_map) -> np.ndarray:
    """Map-frame points ``(M, 3)`` -> UTM ``(M, 3)`` easting, northing, altitude."""
    T = _T(georef)
    return np.asarray(p_map, float) @ T[:3, :3].T + T[:3, 3] + np.asarray(georef["origin_utm"], float)

"""WGS-84 earth model: radii of curvature, normal gravity, frame rates, coordinates.

All functions are pure and jit-able; latitudes and longitudes are geodetic, in radians.
The sine and cosine of latitude come from `sin_cos_lat` (a series that vectorises).
"""

import math

import jax.numpy as jnp

from tanjax.rotations import sinc_series

A = 6378137.0  # semi-major axis (m)
F = 1.0 / 298.257223563  # flattening
B = A * (1.0 - F)  # semi-minor axis (m)
E2 = F * (2.0 - F)  # first eccentricity squared
OMEGA_E = 7.292115e-5  # earth rotation rate (rad/s)
GM = 3.986004418e14  # gravitational constant (m^3/s^2)
GAMMA_E = 9.7803253359  # normal gravity at the equator (m/s^2)
K_SOMIGLIANA = 0.00193185265241  # Somigliana constant k = (b gamma_p - a gamma_e) / (a gamma_e)
M_RATIO = OMEGA_E**2 * A**2 * B / GM  # m = w^2 a^2 b / GM
_HALF_PI_HI, _HALF_PI_LO = 1.5707963267948966, 6.123233995736766e-17  # pi/2 = HI + LO


def sin_cos_lat(lat):
    """(sin L, cos L) of a latitude |L| <= pi/2 to 2.5 ulp, by a series and a square root.

    r = L for |L| <= pi/4, else r = pi/2 - |L| (pi/2 in two parts: r keeps its relative
    accuracy near the poles); sin r = r sinc(r^2) (`sinc_series`), cos r = sqrt(1 - sin^2 r)
    (>= 1/sqrt(2): no cancellation); for |L| > pi/4 they swap, sin L = sign(L) cos r,
    cos L = sin r. On XLA CPU this vectorises, float64 jnp.sin and jnp.cos do not.
    """
    polar = jnp.abs(lat) > 0.25 * math.pi
    r = jnp.where(polar, (_HALF_PI_HI - jnp.abs(lat)) + _HALF_PI_LO, lat)
    sin_r = r * sinc_series(r * r)[0]
    cos_r = jnp.sqrt(1.0 - sin_r * sin_r)
    return jnp.where(polar, jnp.where(lat < 0.0, -cos_r, cos_r), sin_r), jnp.where(polar, sin_r, cos_r)


def _inverse_w(lat):
    """(sin^2 L, 1 / w) with w = sqrt(1 - e^2 sin^2 L) (sqrt(w^2) / w^2: a square root and a
    division vectorise on XLA CPU, its reciprocal square root does not)."""
    s2 = sin_cos_lat(lat)[0] ** 2
    w2 = 1.0 - E2 * s2
    return s2, jnp.sqrt(w2) / w2


def radii(lat):
    """Meridian and transverse radii of curvature (R_M, R_N) in metres.

    R_N = a / w,  R_M = a (1 - e^2) / w^3,  w = sqrt(1 - e^2 sin^2 L).
    """
    _, inv_w = _inverse_w(lat)
    r_n = A * inv_w
    return r_n * (1.0 - E2) * inv_w * inv_w, r_n


def gravity(lat, h):
    """Somigliana normal gravity with the second-order height correction (m/s^2).

    g0 = gamma_e (1 + k sin^2 L) / sqrt(1 - e^2 sin^2 L)
    g  = g0 [1 - 2/a (1 + f + m - 2 f sin^2 L) h + 3 h^2 / a^2]
    """
    s2, inv_w = _inverse_w(lat)
    g0 = GAMMA_E * (1.0 + K_SOMIGLIANA * s2) * inv_w
    return g0 * (1.0 - 2.0 / A * (1.0 + F + M_RATIO - 2.0 * F * s2) * h + 3.0 * h**2 / A**2)


def gravity_ned(lat, h):
    """Normal gravity vector in NED (along the ellipsoid normal, pointing down)."""
    g = gravity(lat, h)
    return jnp.stack([jnp.zeros_like(g), jnp.zeros_like(g), g], axis=-1)


def earth_rate_ned(lat):
    """Earth rotation rate in NED: w_ie^n = Omega [cos L, 0, -sin L]."""
    sl, cl = sin_cos_lat(lat)
    return OMEGA_E * jnp.stack([cl, jnp.zeros_like(lat), -sl], axis=-1)


def transport_rate_ned(lat, h, v_ned):
    """Transport rate w_en^n = [v_E/(R_N+h), -v_N/(R_M+h), -v_E tan L/(R_N+h)]."""
    r_m, r_n = radii(lat)
    sl, cl = sin_cos_lat(lat)
    vn, ve = v_ned[..., 0], v_ned[..., 1]
    return jnp.stack([ve / (r_n + h), -vn / (r_m + h), -ve * (sl / cl) / (r_n + h)], axis=-1)


def geodetic_to_ecef(lat, lon, h):
    """Geodetic (lat, lon, h) to ECEF [x, y, z] (m)."""
    _, r_n = radii(lat)
    sl, cl = sin_cos_lat(lat)
    return jnp.stack(
        [
            (r_n + h) * cl * jnp.cos(lon),
            (r_n + h) * cl * jnp.sin(lon),
            (r_n * (1.0 - E2) + h) * sl,
        ],
        axis=-1,
    )


def ecef_to_geodetic(r_e, iterations=6):
    """ECEF [..., 3] to geodetic (lat, lon, h) by fixed-point iteration on latitude.

    Six iterations converge to below 1e-15 rad for points within 100 km of the surface.
    """
    x, y, z = r_e[..., 0], r_e[..., 1], r_e[..., 2]
    p = jnp.hypot(x, y)
    lon = jnp.arctan2(y, x)
    lat = jnp.arctan2(z, p * (1.0 - E2))
    for _ in range(iterations):
        _, r_n = radii(lat)
        h = p / sin_cos_lat(lat)[1] - r_n
        lat = jnp.arctan2(z, p * (1.0 - E2 * r_n / (r_n + h)))
    _, r_n = radii(lat)
    h = p / sin_cos_lat(lat)[1] - r_n
    return lat, lon, h


def dcm_ecef_from_ned(lat, lon):
    """C_en: rotates NED vectors into ECEF."""
    sl, cl = sin_cos_lat(lat)
    so, co = jnp.sin(lon), jnp.cos(lon)
    return jnp.stack(
        [
            jnp.stack([-sl * co, -so, -cl * co], axis=-1),
            jnp.stack([-sl * so, co, -cl * so], axis=-1),
            jnp.stack([cl, jnp.zeros_like(cl), -sl], axis=-1),
        ],
        axis=-2,
    )


def ne_to_lat_lon(lat, h, d_n, d_e):
    """A small north/east offset (m) as latitude and longitude (rad), first order; a velocity
    (m/s) as their rates (rad/s)."""
    r_m, r_n = radii(lat)
    return d_n / (r_m + h), d_e / ((r_n + h) * sin_cos_lat(lat)[1])


def ned_offset_to_geodetic(lat, lon, h, d_ned):
    """Apply a small north/east/down offset (m) to a geodetic position (first order)."""
    dlat, dlon = ne_to_lat_lon(lat, h, d_ned[..., 0], d_ned[..., 1])
    return lat + dlat, lon + dlon, h - d_ned[..., 2]


def geodetic_to_ned_offset(lat0, lon0, h0, lat, lon, h):
    """North/east/down offset (m) of (lat, lon, h) from (lat0, lon0, h0) (first order)."""
    r_m, r_n = radii(lat0)
    return jnp.stack(
        [(lat - lat0) * (r_m + h0), (lon - lon0) * (r_n + h0) * sin_cos_lat(lat0)[1], h0 - h],
        axis=-1,
    )

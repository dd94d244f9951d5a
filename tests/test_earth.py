"""WGS-84 earth model against published constants and independent formulas.

Published values are from NIMA TR8350.2 (3rd ed., 2000), tables 3.1-3.4. The independent
references (the closed-form normal gravity of the level ellipsoid, Heikkinen's closed-form
ECEF -> geodetic inverse, finite differences of `geodetic_to_ecef`) are written here in NumPy.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from tanjax import earth

DEG = np.pi / 180.0

# NIMA TR8350.2 tables 3.1-3.4 (defining and derived WGS-84 constants).
A_PUB = 6378137.0
INV_F_PUB = 298.257223563
OMEGA_PUB = 7292115.0e-11
GM_PUB = 3986004.418e8
B_PUB = 6356752.3142  # semi-minor axis
E2_PUB = 6.69437999014e-3  # first eccentricity squared
C_POLAR_PUB = 6399593.6258  # polar radius of curvature a^2 / b
GAMMA_E_PUB = 9.7803253359  # normal gravity at the equator
GAMMA_P_PUB = 9.8321849378  # normal gravity at the poles
K_PUB = 0.00193185265241  # Somigliana constant
M_PUB = 0.00344978650684  # w^2 a^2 b / GM


def test_constants_match_published_values():
    # The published derived constants are quoted to 10-12 significant digits: compare
    # at one unit in the last quoted digit.
    assert earth.A == A_PUB and earth.OMEGA_E == OMEGA_PUB and earth.GM == GM_PUB
    assert earth.F == pytest.approx(1.0 / INV_F_PUB, rel=1e-15)
    assert earth.B == pytest.approx(B_PUB, abs=1e-4)
    assert earth.E2 == pytest.approx(E2_PUB, abs=1e-14)
    assert earth.K_SOMIGLIANA == pytest.approx(K_PUB, abs=1e-14)
    assert earth.M_RATIO == pytest.approx(M_PUB, abs=1e-14)


def test_sin_cos_lat_against_long_double_sin_and_cos():
    # Dense over [-pi/2, pi/2], plus the poles, the pi/4 switch and its neighbours, tiny
    # latitudes. Reference: np.sin/np.cos in long double (eps 1e-19).
    q = np.pi / 4
    lat = np.concatenate(
        [
            np.linspace(-np.pi / 2, np.pi / 2, 400001),
            [np.pi / 2, -np.pi / 2, 0.0, 1e-300, -1e-20],
            [q, np.nextafter(q, 0), np.nextafter(q, 1), -q, np.nextafter(-q, 0), np.nextafter(-q, -1)],
        ]
    )
    s, c = (np.asarray(x) for x in earth.sin_cos_lat(jnp.asarray(lat)))
    ref_s, ref_c = np.sin(lat.astype(np.longdouble)), np.cos(lat.astype(np.longdouble))

    def ulps(x, ref):
        return np.abs(x - ref) / np.spacing(np.abs(ref).astype(np.float64))

    # Relative accuracy everywhere, cos L near the poles included (pi/2 - |L| in two
    # parts). Rounding: sin r = r sinc(r^2) ~1.5 ulp (one of sinc, the products); cos r =
    # sqrt(1 - sin^2 r), 1 - sin^2 r >= 1/2, halves the relative error of its argument and
    # adds one half: docstring 2.5 ulp, measured 2.0 (sin) and 1.8 (cos).
    assert np.max(ulps(s, ref_s)) <= 2.5
    assert np.max(ulps(c, ref_c)) <= 2.5
    assert np.all(np.abs(s) <= 1.0) and np.all(c >= 0.0)
    assert np.all(np.sign(s) == np.sign(lat))


def test_radii_of_curvature():
    r_m, r_n = (np.asarray(x) for x in earth.radii(jnp.array([0.0, 45.0 * DEG, 90.0 * DEG])))
    # Equator: R_N = a, R_M = b^2 / a; poles: R_M = R_N = c = a^2 / b (TR8350.2 table 3.3);
    # 45 deg: R_N = a / sqrt(1 - e^2 / 2) = 6388838.2901 m, R_M = R_N (1 - e^2) / (1 - e^2 / 2)
    # = 6367381.8156 m (the usual quoted values). Tolerance 1e-4 m: the last quoted digit.
    np.testing.assert_allclose(r_n, [A_PUB, 6388838.2901, C_POLAR_PUB], rtol=0, atol=1e-4)
    np.testing.assert_allclose(r_m, [B_PUB**2 / A_PUB, 6367381.8156, C_POLAR_PUB], rtol=0, atol=1e-4)


def _normal_gravity_closed_form(lat, h):
    """|gamma| of the WGS-84 level ellipsoid in ellipsoidal coordinates (u, beta), exact at
    any height (TR8350.2 eqs. 4-1, 4-2); built only from a, f, GM, omega."""
    a, f, gm, w = A_PUB, 1.0 / INV_F_PUB, GM_PUB, OMEGA_PUB
    b = a * (1.0 - f)
    e2 = f * (2.0 - f)
    lin_e = np.sqrt(a * a - b * b)

    def q(u):
        return 0.5 * ((1.0 + 3.0 * u * u / lin_e**2) * np.arctan(lin_e / u) - 3.0 * u / lin_e)

    def q_prime(u):
        return 3.0 * (1.0 + u * u / lin_e**2) * (1.0 - u / lin_e * np.arctan(lin_e / u)) - 1.0

    r_n = a / np.sqrt(1.0 - e2 * np.sin(lat) ** 2)
    p = (r_n + h) * np.cos(lat)
    z = (r_n * (1.0 - e2) + h) * np.sin(lat)
    r2 = p * p + z * z
    u = np.sqrt(0.5 * (r2 - lin_e**2) * (1.0 + np.sqrt(1.0 + 4.0 * lin_e**2 * z * z / (r2 - lin_e**2) ** 2)))
    beta = np.arctan2(z * np.sqrt(u * u + lin_e**2), u * p)
    ue2 = u * u + lin_e**2
    wfac = np.sqrt((u * u + lin_e**2 * np.sin(beta) ** 2) / ue2)
    g_u = (
        -(
            gm / ue2
            + w * w * a * a * lin_e / ue2 * q_prime(u) / q(b) * (0.5 * np.sin(beta) ** 2 - 1.0 / 6.0)
            - w * w * u * np.cos(beta) ** 2
        )
        / wfac
    )
    g_b = (w * w * a * a / np.sqrt(ue2) * q(u) / q(b) - w * w * np.sqrt(ue2)) * np.sin(beta) * np.cos(beta) / wfac
    return np.hypot(g_u, g_b)


def test_normal_gravity_at_equator_and_pole():
    # Published gamma_e and gamma_p are quoted to 1e-10 m/s^2.
    assert float(earth.gravity(0.0, 0.0)) == pytest.approx(GAMMA_E_PUB, abs=2e-10)
    assert float(earth.gravity(np.pi / 2, 0.0)) == pytest.approx(GAMMA_P_PUB, abs=2e-10)
    # k follows from its definition (b gamma_p - a gamma_e) / (a gamma_e); the published
    # gammas carry 1e-10 rounding, i.e. 1e-11 relative.
    assert earth.K_SOMIGLIANA == pytest.approx(
        (B_PUB * GAMMA_P_PUB - A_PUB * GAMMA_E_PUB) / (A_PUB * GAMMA_E_PUB), abs=3e-11
    )


def test_gravity_against_closed_form_normal_gravity():
    lat = np.linspace(-90.0, 90.0, 37)[1:-1] * DEG
    for h in (0.0, 100.0, 1000.0, 5000.0, 10000.0):
        exact = _normal_gravity_closed_form(lat, h)
        g = np.asarray(earth.gravity(jnp.asarray(lat), h))
        # On the ellipsoid Somigliana's formula is exact: the only error is the 1e-10
        # rounding of the published gamma_e, k. Above it the series height correction
        # is first order in f, so it is off by O(f^2) of the correction itself (measured
        # ~3 f^2 at the equator): allow 5 f^2 |g0 - g(h)| + 1e-10.
        g0 = _normal_gravity_closed_form(lat, 0.0)
        tol = 5.0 * earth.F**2 * np.abs(g0 - exact) + 1e-10
        assert np.all(np.abs(g - exact) <= tol), (h, np.max(np.abs(g - exact) / tol))


def test_gravity_ned_points_down():
    g = np.asarray(earth.gravity_ned(jnp.array([0.3, -1.2]), jnp.array([10.0, 2000.0])))
    assert g.shape == (2, 3)
    np.testing.assert_array_equal(g[:, :2], 0.0)
    np.testing.assert_array_equal(g[:, 2], np.asarray(earth.gravity(jnp.array([0.3, -1.2]), jnp.array([10.0, 2000.0]))))


def test_ecef_of_known_points():
    # Equator/prime meridian, equator/90E at height, north pole, 45N on the ellipsoid with
    # the published R_N(45) = 6388838.2901 m: agreement to the 1e-4 m quoted digits.
    lat = jnp.array([0.0, 0.0, 90.0 * DEG, 45.0 * DEG, -45.0 * DEG])
    lon = jnp.array([0.0, 90.0 * DEG, 0.0, 0.0, 180.0 * DEG])
    h = jnp.array([0.0, 1000.0, 0.0, 0.0, 0.0])
    s = np.sqrt(0.5)
    rn45 = 6388838.2901
    expected = np.array(
        [
            [A_PUB, 0.0, 0.0],
            [0.0, A_PUB + 1000.0, 0.0],
            [0.0, 0.0, B_PUB],
            [rn45 * s, 0.0, rn45 * (1.0 - E2_PUB) * s],
            [-rn45 * s, 0.0, -rn45 * (1.0 - E2_PUB) * s],
        ]
    )
    np.testing.assert_allclose(np.asarray(earth.geodetic_to_ecef(lat, lon, h)), expected, rtol=0, atol=2e-4)


def _heikkinen(r):
    """Closed-form ECEF -> geodetic (Heikkinen 1982), an independent inverse."""
    a = A_PUB
    b = a * (1.0 - 1.0 / INV_F_PUB)  # not the 0.1 mm-rounded B_PUB: that shifts lat by 1e-11
    e2 = 1.0 - (b / a) ** 2
    ep2 = (a * a - b * b) / (b * b)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    p = np.hypot(x, y)
    f_ = 54.0 * b * b * z * z
    g = p * p + (1.0 - e2) * z * z - e2 * (a * a - b * b)
    c = e2 * e2 * f_ * p * p / g**3
    s = np.cbrt(1.0 + c + np.sqrt(c * c + 2.0 * c))
    k = s + 1.0 + 1.0 / s
    pp = f_ / (3.0 * k * k * g * g)
    q = np.sqrt(1.0 + 2.0 * e2 * e2 * pp)
    r0 = -pp * e2 * p / (1.0 + q) + np.sqrt(
        0.5 * a * a * (1.0 + 1.0 / q) - pp * (1.0 - e2) * z * z / (q * (1.0 + q)) - 0.5 * pp * p * p
    )
    u = np.hypot(p - e2 * r0, z)
    v = np.sqrt((p - e2 * r0) ** 2 + (1.0 - e2) * z * z)
    z0 = b * b * z / (a * v)
    return np.arctan((z + ep2 * z0) / p), np.arctan2(y, x), u * (1.0 - b * b / (a * v))


@pytest.fixture(scope="module")
def geodetic_grid():
    rng = np.random.default_rng(1)
    n = 2000
    lat = rng.uniform(-89.0, 89.0, n) * DEG
    lon = rng.uniform(-180.0, 180.0, n) * DEG
    h = rng.uniform(-500.0, 100e3, n)
    return lat, lon, h


def test_geodetic_ecef_round_trip(geodetic_grid):
    lat, lon, h = geodetic_grid
    r = earth.geodetic_to_ecef(jnp.asarray(lat), jnp.asarray(lon), jnp.asarray(h))
    lat2, lon2, h2 = (np.asarray(x) for x in earth.ecef_to_geodetic(r))
    # Six fixed-point iterations converge far below double precision within 100 km of the
    # surface; what remains is rounding: a few ulp of lat/lon (ulp(1.5) = 2.2e-16 rad ->
    # allow 1e-15) and of the ECEF coordinates (ulp(6.4e6 m) = 0.9 nm -> allow 1e-8 m in h).
    np.testing.assert_allclose(lat2, lat, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.angle(np.exp(1j * (lon2 - lon))), 0.0, atol=1e-15)
    np.testing.assert_allclose(h2, h, rtol=0, atol=1e-8)
    # And against Heikkinen's independent closed form, with the same rounding allowance.
    lat3, lon3, h3 = _heikkinen(np.asarray(r))
    np.testing.assert_allclose(lat2, lat3, rtol=0, atol=1e-15)
    np.testing.assert_allclose(h2, h3, rtol=0, atol=1e-8)


def test_ned_axes_are_the_geodetic_derivatives():
    # Columns of C_en are the north, east and down unit vectors: the normalised finite
    # differences of geodetic_to_ecef along lat, lon and -h. Central differences with
    # 1e-6 rad / 1 m steps: truncation 1e-12, rounding 1e-9 m / 6 m = 2e-10.
    lat, lon, h = 0.6, -2.1, 350.0
    c_en = np.asarray(earth.dcm_ecef_from_ned(lat, lon))

    def d(dlat, dlon, dh):
        fwd = np.asarray(earth.geodetic_to_ecef(lat + dlat, lon + dlon, h + dh))
        bwd = np.asarray(earth.geodetic_to_ecef(lat - dlat, lon - dlon, h - dh))
        v = fwd - bwd
        return v / np.linalg.norm(v)

    np.testing.assert_allclose(c_en[:, 0], d(1e-6, 0, 0), atol=1e-9)
    np.testing.assert_allclose(c_en[:, 1], d(0, 1e-6, 0), atol=1e-9)
    np.testing.assert_allclose(c_en[:, 2], -d(0, 0, 1.0), atol=1e-9)
    np.testing.assert_allclose(c_en.T @ c_en, np.eye(3), atol=1e-15)


def test_earth_rate_is_the_ecef_z_axis():
    lat = jnp.linspace(-1.5, 1.5, 7)
    lon = jnp.linspace(-3.0, 3.0, 7)
    w_n = earth.earth_rate_ned(lat)
    w_e = np.einsum("nij,nj->ni", np.asarray(earth.dcm_ecef_from_ned(lat, lon)), np.asarray(w_n))
    # Rotating back to ECEF must give [0, 0, Omega]: rounding of 1e-16 * Omega.
    np.testing.assert_allclose(w_e, np.tile([0.0, 0.0, OMEGA_PUB], (7, 1)), rtol=0, atol=1e-19)


def test_transport_rate_is_the_rotation_rate_of_the_ned_frame():
    # Move along a straight NED velocity; the NED frame's rotation rate relative to ECEF is
    # [w_en x] = C_ne dC_en/dt. Central difference over +-0.5 s: truncation (v dt / R)^2 ~
    # 1e-11 relative, rounding 1e-16 / 1 s against rates of 1e-5 rad/s: 1e-10 relative.
    lat0, lon0, h0 = 0.8, 0.2, 1200.0
    v = np.array([25.0, -18.0, 3.0])
    r_m, r_n = (float(x) for x in earth.radii(lat0))

    def frame(t):
        lat = lat0 + v[0] * t / (r_m + h0)
        lon = lon0 + v[1] * t / ((r_n + h0) * np.cos(lat0))
        return np.asarray(earth.dcm_ecef_from_ned(lat, lon))

    dt = 0.5
    c_dot = (frame(dt) - frame(-dt)) / (2 * dt)
    w_skew = frame(0.0).T @ c_dot
    w_fd = np.array([w_skew[2, 1], w_skew[0, 2], w_skew[1, 0]])
    w = np.asarray(earth.transport_rate_ned(lat0, h0, jnp.asarray(v)))
    # h stays h0 in `frame`: the rates use the radii at h0 as transport_rate_ned does.
    np.testing.assert_allclose(w, w_fd, rtol=1e-8, atol=1e-15)


def test_ned_offset_round_trip_and_first_order_accuracy():
    rng = np.random.default_rng(2)
    lat0, lon0, h0 = 0.7, -1.3, 420.0
    d = rng.uniform(-1.0, 1.0, (500, 3)) * np.array([5000.0, 5000.0, 200.0])
    lat, lon, h = earth.ned_offset_to_geodetic(lat0, lon0, h0, jnp.asarray(d))
    d2 = np.asarray(earth.geodetic_to_ned_offset(lat0, lon0, h0, lat, lon, h))
    # The two functions are exact inverses; only rounding of lat ~ 0.7 (1e-16 rad =
    # 0.7 nm) remains: 1e-8 m.
    np.testing.assert_allclose(d2, d, rtol=0, atol=1e-8)
    # First order: compared with the exact offset C_ne (r - r0) the error is the earth's
    # curvature over the offset, |d|^2 / (2R) in down plus O(|d| h / R); bound |d|^2 / R.
    r = np.asarray(earth.geodetic_to_ecef(lat, lon, h))
    r0 = np.asarray(earth.geodetic_to_ecef(lat0, lon0, h0))
    exact = (r - r0) @ np.asarray(earth.dcm_ecef_from_ned(lat0, lon0))
    bound = np.sum(d**2, axis=1) / 6.3e6 + 1e-9
    assert np.all(np.linalg.norm(exact - d, axis=1) <= bound)
    # ... and the bound is not vacuous: the curvature drop is seen.
    assert np.max(np.linalg.norm(exact - d, axis=1) / bound) > 0.3

"""Rotations against NumPy/SciPy references: elementary rotations, expm, polar decomposition."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from tanjax import rotations as rot

RNG = np.random.default_rng(7)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _skew_np(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _random_euler(n):
    # Pitch kept 0.01 rad away from +-pi/2, where roll and yaw are not separable.
    return (
        RNG.uniform(-np.pi, np.pi, n),
        RNG.uniform(-np.pi / 2 + 0.01, np.pi / 2 - 0.01, n),
        RNG.uniform(-np.pi, np.pi, n),
    )


def _random_rotvec(n, angle, rng=RNG):
    axis = rng.standard_normal((n, 3))
    return axis / np.linalg.norm(axis, axis=1, keepdims=True) * np.asarray(angle)[..., None]


def test_mat3_matvec3_dot3_match_matmul():
    a, b, v, u = (RNG.standard_normal(s) for s in [(5, 3, 3), (5, 3, 3), (5, 3), (5, 3)])
    # Same products in a different summation order: a few ulp of values ~3.
    np.testing.assert_allclose(np.asarray(rot.mat3(jnp.asarray(a), jnp.asarray(b))), a @ b, atol=1e-14)
    np.testing.assert_allclose(
        np.asarray(rot.matvec3(jnp.asarray(a), jnp.asarray(v))), np.einsum("nij,nj->ni", a, v), atol=1e-14
    )
    np.testing.assert_allclose(np.asarray(rot.dot3(jnp.asarray(u), jnp.asarray(v))), np.sum(u * v, axis=1), atol=1e-14)


def test_skew_is_the_cross_product():
    v, u = RNG.standard_normal((2, 10, 3))
    k = np.asarray(rot.skew(jnp.asarray(v)))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", k, u), np.cross(v, u), atol=1e-14)
    np.testing.assert_array_equal(k, -np.swapaxes(k, -1, -2))


def test_dcm_from_euler_is_zyx_product():
    roll, pitch, yaw = _random_euler(50)
    c = np.asarray(rot.dcm_from_euler(jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(yaw)))
    ref = np.stack([_rz(y) @ _ry(p) @ _rx(r) for r, p, y in zip(roll, pitch, yaw)])
    # Same trigonometric products, different association: a few ulp.
    np.testing.assert_allclose(c, ref, atol=1e-15)
    np.testing.assert_allclose(c @ np.swapaxes(c, -1, -2), np.broadcast_to(np.eye(3), c.shape), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(c), 1.0, atol=1e-15)


def test_euler_dcm_round_trip():
    roll, pitch, yaw = _random_euler(1000)
    c = rot.dcm_from_euler(jnp.asarray(roll), jnp.asarray(pitch), jnp.asarray(yaw))
    r2, p2, y2 = (np.asarray(x) for x in rot.euler_from_dcm(c))
    # arcsin/arctan2 of entries carrying 1 ulp: the roll/yaw arctan2 arguments are scaled by
    # cos(pitch) >= sin(0.01), which amplifies 1e-16 to 1e-14 near the pitch limit.
    np.testing.assert_allclose(p2, pitch, atol=1e-13)
    for got, want in ((r2, roll), (y2, yaw)):
        np.testing.assert_allclose(np.angle(np.exp(1j * (got - want))), 0.0, atol=1e-13)


def _sinc_reference(t):
    """sin(t)/t and (1 - cos t)/t^2 = 2 sin^2(t/2) / t^2 in long double (80-bit on x86,
    eps 1e-19): closed forms, the second without the cancellation of 1 - cos t."""
    t = np.asarray(t, dtype=np.longdouble)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (np.where(t > 0, np.sin(t) / t, 1.0), np.where(t > 0, 2.0 * (np.sin(0.5 * t) / t) ** 2, 0.5))


def test_sinc_series_is_exact_to_rounding_up_to_one_radian():
    t = np.concatenate([[0.0, 1e-300, 1e-8], np.linspace(1e-4, 1.0, 20001)])
    a, b = (np.asarray(x) for x in rot.sinc_series(jnp.asarray(t * t)))
    ref_a, ref_b = _sinc_reference(t)
    # Truncation below 1/19! = 8e-18 (the docstring's bound); what remains is the rounding
    # of the Horner sums: the last step 1 - t^2 (...) rounds to half an ulp and passes on
    # the inner error times t^2 <= 1, so one ulp of a in [0.84, 1) (1.1e-16) and of b in
    # [0.46, 0.5) (5.6e-17). Measured 1.0e-16 and 3.8e-17.
    assert np.max(np.abs(a - ref_a)) <= 1.1e-16
    assert np.max(np.abs(b - ref_b)) <= 5.6e-17


@pytest.mark.parametrize("t", [3.0, 4.0])
def test_sinc_series_truncation_is_the_first_omitted_term(t):
    # Beyond the range the error is the alternating series' tail: the first omitted terms
    # t^18 / 19! (a) and t^18 / 20! (b) less the next ones, smaller by r = t^2 / (20 * 21)
    # and t^2 / (21 * 22), plus the third: between 1 - r and 1 of the first term, with a
    # margin (~r^2 > 3e-4) far above the rounding (1e-16 / 3e-9). The docstring's bound at
    # t = 1 is this first term.
    a, b = (float(x) for x in rot.sinc_series(jnp.asarray(t * t)))
    ref_a, ref_b = (float(x) for x in _sinc_reference(t))
    first_a, first_b = t**18 / math.factorial(19), t**18 / math.factorial(20)
    assert 1.0 - t * t / 420.0 <= (a - ref_a) / first_a <= 1.0
    assert 1.0 - t * t / 462.0 <= (b - ref_b) / first_b <= 1.0


def test_rotvec_exp_matches_expm():
    for angle in (0.0, 1e-12, 1e-8, 0.99e-4, 1.01e-4, 1e-3, 0.1, 1.0, 2.5, 3.1, np.pi):
        phi = _random_rotvec(20, np.full(20, angle))
        c = np.asarray(rot.rotvec_exp(jnp.asarray(phi)))
        ref = np.stack([scipy.linalg.expm(_skew_np(p)) for p in phi])
        # Rodrigues with its series up to 1 rad, the closed form above, vs Pade expm: the
        # difference is rounding, a few ulp of entries ~1.
        np.testing.assert_allclose(c, ref, rtol=0, atol=2e-15, err_msg=f"angle {angle}")


def test_rotvec_exp_small_matches_expm_up_to_one_radian():
    rng = np.random.default_rng(8)  # RNG's stream stays that of the other tests
    angles = np.concatenate([[0.0, 1e-12, 1e-8, 1e-4], np.geomspace(1e-3, 1.0, 100)])
    phi = _random_rotvec(angles.size, angles, rng)
    c = np.asarray(rot.rotvec_exp_small(jnp.asarray(phi)))
    ref = np.stack([scipy.linalg.expm(_skew_np(p)) for p in phi])
    # The series coefficients carry at most 1.1e-16 (test above), the entries of I + a K +
    # b K^2 a few roundings more, expm its own: 4 ulp of 1 (measured 2.2e-16).
    np.testing.assert_allclose(c, ref, rtol=0, atol=9e-16)
    # rotvec_exp switches to its closed form above 1 rad: the same accuracy on both sides.
    near = _random_rotvec(60, np.repeat([1.0 - 1e-9, 1.0, 1.0 + 1e-9], 20), rng)
    ref_near = np.stack([scipy.linalg.expm(_skew_np(p)) for p in near])
    np.testing.assert_allclose(np.asarray(rot.rotvec_exp(jnp.asarray(near))), ref_near, rtol=0, atol=9e-16)
    # Beyond the range it degrades as the series: 1e-12 at 2 rad (t^18 / 19! per entry).
    phi2 = _random_rotvec(1, 2.0, rng)
    err2 = np.abs(np.asarray(rot.rotvec_exp_small(jnp.asarray(phi2)))[0] - scipy.linalg.expm(_skew_np(phi2[0]))).max()
    assert 1e-13 < err2 < 1e-11


def test_rotvec_log_exp_round_trip():
    # Tiny angles (series branch), the 1e-4 switch, up to pi - 1e-6.
    angles = np.concatenate(
        [
            [0.0, 1e-15, 1e-12, 1e-9, 1e-6, 0.99e-4, 1.01e-4],
            np.geomspace(1e-3, np.pi - 1e-3, 40),
            np.pi - np.array([1e-4, 1e-5, 1e-6]),
        ]
    )
    phi = _random_rotvec(angles.size, angles)
    back = np.asarray(rot.rotvec_log(rot.rotvec_exp(jnp.asarray(phi))))
    err = np.linalg.norm(back - phi, axis=1)
    # The angle comes from atan2 of (|v|/2, (tr - 1)/2), both with ~1e-16 absolute rounding:
    # ~1e-16 everywhere. The direction is that of v = 2 sin(t) n, whose entries carry 1e-16
    # absolute: a relative error 1e-16 / (2 sin t), large only near pi (1e-10 at pi - 1e-6).
    # Allow 1e-15 + 3e-16 t / sin(t).
    tol = 1e-15 + 3e-16 * angles / np.maximum(np.sin(angles), 1e-300)
    assert np.all(err <= tol), np.max(err / tol)


def test_quaternion_dcm_round_trip_all_shepperd_branches():
    # Random rotations plus ones near pi about each axis, which select each of Shepperd's
    # four branches (largest of trace, C_xx, C_yy, C_zz).
    phi = np.concatenate([_random_rotvec(200, RNG.uniform(0, np.pi, 200)), np.diag([3.1, 3.1, 3.1]), np.zeros((1, 3))])
    c = rot.rotvec_exp(jnp.asarray(phi))
    q = rot.quat_from_dcm(c)
    qn = np.asarray(q)
    np.testing.assert_allclose(np.linalg.norm(qn, axis=1), 1.0, atol=1e-15)
    assert np.all(qn[:, 0] >= 0.0)
    # Each branch divides by its largest component (>= 1/2): rounding stays a few ulp.
    np.testing.assert_allclose(np.asarray(rot.dcm_from_quat(q)), np.asarray(c), atol=2e-15)
    # And the same quaternion as from the rotation vector (sign fixed by w >= 0).
    q_rv = np.asarray(rot.quat_from_rotvec(jnp.asarray(phi)))
    np.testing.assert_allclose(qn, q_rv * np.sign(q_rv[:, :1] + 1e-300), atol=2e-15)


def test_quat_from_rotvec_agrees_with_rotvec_exp():
    for angle in (0.0, 1e-10, 0.99e-4, 1.01e-4, 0.5, 3.0):
        phi = _random_rotvec(20, np.full(20, angle))
        c_q = np.asarray(rot.dcm_from_quat(rot.quat_from_rotvec(jnp.asarray(phi))))
        np.testing.assert_allclose(c_q, np.asarray(rot.rotvec_exp(jnp.asarray(phi))), atol=2e-15)


def test_quat_multiply_composes_rotations():
    p = rot.quat_from_rotvec(jnp.asarray(_random_rotvec(30, RNG.uniform(0, 3, 30))))
    q = rot.quat_from_rotvec(jnp.asarray(_random_rotvec(30, RNG.uniform(0, 3, 30))))
    lhs = np.asarray(rot.dcm_from_quat(rot.quat_multiply(p, q)))
    rhs = np.asarray(rot.dcm_from_quat(p)) @ np.asarray(rot.dcm_from_quat(q))
    np.testing.assert_allclose(lhs, rhs, atol=3e-15)


@pytest.mark.parametrize("eps", [1e-3, 1e-6])
def test_orthonormalize(eps):
    c = np.asarray(rot.rotvec_exp(jnp.asarray(_random_rotvec(100, RNG.uniform(0, 3, 100)))))
    noisy = c + eps * RNG.standard_normal(c.shape)
    fixed = np.asarray(rot.orthonormalize(jnp.asarray(noisy)))
    err_before = np.abs(noisy @ np.swapaxes(noisy, -1, -2) - np.eye(3)).max()
    err_after = np.abs(fixed @ np.swapaxes(fixed, -1, -2) - np.eye(3)).max()
    # C <- C - (C C^T - I) C / 2 squares the orthogonality error: E -> (3/4) E^2 + O(E^3),
    # with |E| <= err_before; allow E^2 plus rounding.
    assert err_after <= err_before**2 + 1e-15
    assert err_before > 1e-1 * eps  # the perturbation was real
    # It moves C to the nearest rotation (the polar factor U V^T) to the same order.
    u, _, vt = np.linalg.svd(noisy)
    np.testing.assert_allclose(fixed, u @ vt, atol=3 * err_before**2 + 1e-15)

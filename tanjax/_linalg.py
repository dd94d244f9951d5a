"""Closed forms for the 2 x 2 and 3 x 3 matrices of the terrain-aiding methods.

Batched LAPACK calls (`jnp.linalg.solve`, `inv`, `cholesky`, `eigvalsh`) over tracks x bank
members split their batch over XLA's CPU thread pool and wait for it from inside a device's
execution; with one device per core both pool threads can be such executions, and the run
deadlocks (seen with SITAN's 36-member bank at 500 tracks per device on two cores). These
closed forms are plain array arithmetic, vmapped like the rest.
"""

import jax.numpy as jnp


def inv2(M):
    """Inverse and determinant of 2x2 matrices [..., 2, 2]."""
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    adj = jnp.stack([jnp.stack([M[..., 1, 1], -M[..., 0, 1]], -1), jnp.stack([-M[..., 1, 0], M[..., 0, 0]], -1)], -2)
    return adj / det[..., None, None], det


def normalised2(e, M):
    """e^T M^-1 e of a 2-vector against a 2x2 covariance (one of each)."""
    M_inv, _ = inv2(M)
    return e @ M_inv @ e


def cholesky2(M):
    """Lower Cholesky factor of symmetric positive definite 2x2 matrices [..., 2, 2]."""
    l00 = jnp.sqrt(M[..., 0, 0])
    l10 = M[..., 1, 0] / l00
    l11 = jnp.sqrt(M[..., 1, 1] - l10 * l10)
    zero = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, zero], -1), jnp.stack([l10, l11], -1)], -2)


def eig_min2(M):
    """Least eigenvalue of symmetric 2x2 matrices [..., 2, 2]."""
    h = 0.5 * (M[..., 0, 0] + M[..., 1, 1])
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    return h - jnp.sqrt(jnp.maximum(h * h - det, 0.0))


def positive_definite2(M):
    """Whether symmetric 2x2 matrices are positive definite (both eigenvalues > 0)."""
    return (M[..., 0, 0] > 0) & (M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0] > 0)


def solve3(M, b):
    """x with M x = b for one 3x3 matrix M and vector b [3] (Cramer's rule)."""
    c0, c1, c2 = M[:, 0], M[:, 1], M[:, 2]
    det = jnp.dot(c0, jnp.cross(c1, c2))
    return (
        jnp.stack([jnp.dot(b, jnp.cross(c1, c2)), jnp.dot(c0, jnp.cross(b, c2)), jnp.dot(c0, jnp.cross(c1, b))]) / det
    )

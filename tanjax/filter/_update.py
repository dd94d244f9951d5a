"""Generic closed-loop measurement update: Joseph form, chi-square gate, row and track masks."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import solve_triangular

from tanjax.filter._state import Estimate, feedback


class Linearized(NamedTuple):
    """A measurement linearised at the estimate: residual = predicted - measured [m],
    with residual = H x + v, v ~ N(0, R), x the error state; valid [m] masks rows.

    R is either a vector [m] of independent row variances or a full covariance [m, m].
    R_true [m] (with a vector R), where given, is the rows' actual error variance, at most R:
    the gain and the gate keep R (a deliberately cautious, suboptimal gain), and the Joseph
    form, valid for any gain, gives the posterior covariance with R_true (rows in turn: each
    row's gain from the covariance that the rows before it left)."""

    residual: jax.Array  # [m]
    H: jax.Array  # [m, 18]
    R: jax.Array  # [m] or [m, m]
    valid: jax.Array  # [m] bool
    gain_mask: jax.Array | None = None  # [18] bool: states the update may correct (None: all)
    R_true: jax.Array | None = None  # [m] the covariance's row variances (None: R)


class UpdateInfo(NamedTuple):
    """What one update saw: innovation (measured minus predicted; 0 on masked rows), its
    covariance S = H P H^T + R (identity rows and columns on masked rows), and whether the
    update was applied (enabled, at least one valid row, and inside the gate)."""

    innovation: jax.Array  # [m]
    S: jax.Array  # [m, m]
    accepted: jax.Array  # () bool


def _scalar_update(carry, row):
    """One unit-variance row (h, r), its actual variance q (1 but with R_true): Joseph update
    of (P, dx) and its NIS term.

    u = P h, s = h u + 1, k = mask * u / s, nu = r - h dx; dx += k nu;
    P <- (I - k h) P (I - k h)^T + q k k^T, as AP = P - k u^T, AP h = u - k (s - 1),
    P = AP - (AP h) k^T + q k k^T (O(n^2), I - k h never formed).
    """
    P, dx, nis, mask = carry
    h, r, q = row
    u = P @ h
    s = h @ u + 1.0
    k = jnp.where(mask, u / s, 0.0)
    nu = r - h @ dx
    AP = P - jnp.outer(k, u)
    P = AP - jnp.outer(u - k * (s - 1.0), k) + q * jnp.outer(k, k)
    return (P, dx + k * nu, nis + nu**2 / s, mask), None


def error_update(est: Estimate, meas: Linearized, enabled, params):
    """Kalman update of the error state from a linearised measurement, then feedback and
    reset (the prior error estimate is zero):

        S = H P H^T + R,  K = P H^T S^-1,  dx = K residual
        P+ = (I - K H) P (I - K H)^T + K R K^T         (Joseph form, symmetrised; R_true
                                                        for R here where given)
        accepted = enabled and m > 0 and residual^T S^-1 residual <= chi2_p(m)

    evaluated exactly by sequential processing: the rows are whitened (divided by their
    sigma, or by the Cholesky factor of a full R) and applied one at a time as scalar
    Joseph updates, whose normalised innovations nu_i^2 / s_i sum to the NIS.
    With a gain mask the gain rows of the other states are zero: a suboptimal gain, for
    which the Joseph form (valid for any gain) still gives the true posterior covariance.
    Rows with valid[i] = False get zero H row, zero residual and unit variance without
    cross terms, so their gain is exactly zero and the shapes stay static; m counts the
    valid rows. When not accepted the estimate is returned unchanged (jnp.where, no
    branch), so a disabled update under vmap costs the same and changes nothing.
    """
    valid = jnp.asarray(meas.valid, dtype=bool)
    H = jnp.where(valid[:, None], meas.H, 0.0)
    residual = jnp.where(valid, meas.residual, 0.0)
    q = jnp.ones(residual.shape[0])  # each whitened row's actual variance
    if meas.R.ndim == 1:
        var = jnp.where(valid, meas.R, 1.0)
        R = jnp.diag(var)
        sigma = jnp.sqrt(var)
        Hw, rw = H / sigma[:, None], residual / sigma
        if meas.R_true is not None:
            q = jnp.where(valid, meas.R_true / var, 1.0)
    else:
        if meas.R_true is not None:
            raise ValueError("Linearized.R_true needs a vector R")
        R = jnp.where(valid[:, None] & valid[None, :], meas.R, 0.0) + jnp.diag(jnp.where(valid, 0.0, 1.0))
        L = jnp.linalg.cholesky(R)
        Hw = solve_triangular(L, H, lower=True)
        rw = solve_triangular(L, residual, lower=True)
    S = H @ est.P @ H.T + R
    m = residual.shape[0]
    n = est.P.shape[0]
    mask = jnp.ones(n, bool) if meas.gain_mask is None else meas.gain_mask
    carry = (est.P, jnp.zeros(n), jnp.zeros(()), mask)
    (P, dx, nis, _), _ = jax.lax.scan(_scalar_update, carry, (Hw, rw, q), unroll=min(m, 3))
    n_valid = jnp.sum(valid)
    accepted = jnp.asarray(enabled, dtype=bool) & (n_valid > 0) & (nis <= params.gate_threshold[n_valid])
    updated = feedback(est, dx, 0.5 * (P + P.T), params)
    est = jax.tree.map(lambda new, old: jnp.where(accepted, new, old), updated, est)
    return est, UpdateInfo(-residual, 0.5 * (S + S.T), accepted)

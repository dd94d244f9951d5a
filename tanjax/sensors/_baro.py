"""Barometric altimeter error model (paper eq. 10), one track, one sample at a time.

The printed state matrix of eq. 10 is garbled (five rows for four states). We use the
physical content of its legend: the sensor reads a lagged altitude, offset by a slowly
changing atmospheric error, a bias and a scale factor,

    h_b = h + dh_pco + dh_dy + dh_b + dh_sf h + v,   v ~ N(0, sigma_v^2)

    d(dh_pco)/dt = -dh_pco / tau_pco + w     Gauss-Markov, stationary sigma_pco
    dh_dy = h_lag - h,   d(h_lag)/dt = (h - h_lag) / tau_dy   first-order device lag
    dh_b, dh_sf: random constants, 1-sigma 5 m and 0.01 (the paper's values).

Between two samples dt apart the true altitude is taken linear (its rate (h1 - h0) / dt), so
the lag error evolves exactly as

    dh_dy(t + dt) = phi dh_dy(t) - tau_dy (h1 - h0) / dt (1 - phi),   phi = exp(-dt / tau_dy):

a steady climb at rate r reads tau_dy r low, and tau_dy = 0 removes the lag. The first
sample has no predecessor and takes the rate as zero (the sensor starts settled).
tau_pco = 500 s and tau_dy = 1 s are the paper's; it gives no sigma_pco or sigma_v, so the
defaults 1 m and 0.5 m are our choice.
"""

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax.sensors._noise import gauss_markov

BARO_NOISE_DIM = 2
"""Columns of z per barometer sample: atmospheric-error drive 0, white noise 1."""


class BaroParams(NamedTuple):
    """Barometer error parameters (SI): 1-sigma bias (m) and scale factor (-), atmospheric
    Gauss-Markov sigma (m) and time constant (s), device lag time constant (s), white noise (m)."""

    bias_sigma: float
    scale_factor_sigma: float
    atmospheric_sigma: float
    atmospheric_tau: float
    delay_tau: float
    noise_sigma: float


@dataclass(frozen=True)
class BaroConfig:
    """[baro]: barometric altimeter errors (1-sigma values)."""

    bias_sigma_m: float = field(default=5.0, metadata={"min": 0.0, "max": 1e3, "doc": "turn-on bias"})
    scale_factor_sigma: float = field(default=0.01, metadata={"min": 0.0, "max": 1.0, "doc": "scale-factor error (-)"})
    atmospheric_sigma_m: float = field(
        default=1.0, metadata={"min": 0.0, "max": 1e3, "doc": "atmospheric-change error"}
    )
    atmospheric_tau_s: float = field(default=500.0, metadata={"min": 0.0, "max": 1e7, "doc": "its time constant"})
    delay_tau_s: float = field(default=1.0, metadata={"min": 0.0, "max": 100.0, "doc": "device lag time constant"})
    noise_sigma_m: float = field(default=0.5, metadata={"min": 0.0, "max": 1e3, "doc": "white measurement noise"})

    def params(self) -> BaroParams:
        return BaroParams(
            bias_sigma=float(self.bias_sigma_m),
            scale_factor_sigma=float(self.scale_factor_sigma),
            atmospheric_sigma=float(self.atmospheric_sigma_m),
            atmospheric_tau=float(self.atmospheric_tau_s),
            delay_tau=float(self.delay_tau_s),
            noise_sigma=float(self.noise_sigma_m),
        )


class BaroState(NamedTuple):
    """Per-track barometer state: atmospheric error, lag error h_lag - h (m), bias (m),
    scale factor (-), the previous true altitude (m) and whether there was one."""

    atmospheric: jax.Array
    delay_error: jax.Array
    bias: jax.Array
    scale_factor: jax.Array
    h_prev: jax.Array
    started: jax.Array


def init_baro(key, params: BaroParams) -> BaroState:
    """Draw a track's bias, scale factor and (stationary) atmospheric error."""
    z = jax.random.normal(key, (3,))
    return BaroState(
        atmospheric=params.atmospheric_sigma * z[0],
        delay_error=jnp.zeros(()),
        bias=params.bias_sigma * z[1],
        scale_factor=params.scale_factor_sigma * z[2],
        h_prev=jnp.zeros(()),
        started=jnp.zeros((), dtype=bool),
    )


def baro_measure(state: BaroState, params: BaroParams, z, h_true, dt):
    """Advance the errors over the dt since the last sample and read h_true: -> (state, h_meas)."""
    rate = jnp.where(state.started, (h_true - state.h_prev) / dt, 0.0)
    phi = jnp.exp(-jnp.asarray(dt, float) / params.delay_tau)
    delay_error = phi * state.delay_error - params.delay_tau * rate * (1.0 - phi)
    atmospheric = gauss_markov(state.atmospheric, z[0], params.atmospheric_sigma, params.atmospheric_tau, dt)
    h_meas = h_true + atmospheric + delay_error + state.bias + state.scale_factor * h_true + params.noise_sigma * z[1]
    state = state._replace(
        atmospheric=atmospheric, delay_error=delay_error, h_prev=jnp.asarray(h_true, float), started=jnp.ones((), bool)
    )
    return state, h_meas

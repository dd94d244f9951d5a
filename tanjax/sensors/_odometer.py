"""Odometer error model (paper eq. 11), one track, one sample at a time.

    v_meas = (1 + s) |V| + n,   n ~ N(0, sigma^2),   s: random constant scale-factor error.

With a pulse quantum q (m per pulse, e.g. wheel circumference / pulses per turn) the
sensor counts whole pulses over the sample interval and carries the fraction:

    c = (1 + s) |V| dt / q + r,   pulses = floor(c),   r <- c - pulses,   v = pulses q / dt + n,

so the summed distance never drifts from the (scaled) true distance by more than one pulse.
|V| is the speed over the sample interval (the engine passes the interval's mean speed or
the speed at the sample). The paper gives no sigma; the default 0.1 m/s is our choice.
"""

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

ODOMETER_NOISE_DIM = 1
"""Columns of z per odometer sample: white noise 0."""


class OdometerParams(NamedTuple):
    """Odometer error parameters (SI): white noise (m/s), 1-sigma scale factor (-), pulse
    quantum (m; 0: no quantisation)."""

    noise_sigma: float
    scale_factor_sigma: float
    quantum: float


@dataclass(frozen=True)
class OdometerConfig:
    """[odometer]: speed-sensor errors."""

    noise_sigma_m_per_s: float = field(
        default=0.1, metadata={"min": 0.0, "max": 100.0, "doc": "white speed noise (1-sigma)"}
    )
    scale_factor_sigma: float = field(
        default=0.0, metadata={"min": 0.0, "max": 1.0, "doc": "scale-factor error (1-sigma, -)"}
    )
    quantum_m: float = field(default=0.0, metadata={"min": 0.0, "max": 10.0, "doc": "distance per pulse (0: none)"})

    def params(self) -> OdometerParams:
        return OdometerParams(
            noise_sigma=float(self.noise_sigma_m_per_s),
            scale_factor_sigma=float(self.scale_factor_sigma),
            quantum=float(self.quantum_m),
        )


class OdometerState(NamedTuple):
    """Per-track odometer state: scale factor (-) and the pulse fraction carried over."""

    scale_factor: jax.Array
    remainder: jax.Array


def init_odometer(key, params: OdometerParams) -> OdometerState:
    """Draw a track's scale-factor error."""
    return OdometerState(params.scale_factor_sigma * jax.random.normal(key, ()), jnp.zeros(()))


def odometer_measure(state: OdometerState, params: OdometerParams, z, speed_true, dt):
    """One speed sample over the interval dt: -> (state, speed_meas)."""
    speed = (1.0 + state.scale_factor) * speed_true
    on = params.quantum > 0
    q = jnp.where(on, params.quantum, 1.0)
    counts = speed * dt / q + state.remainder
    pulses = jnp.floor(counts)
    speed = jnp.where(on, pulses * q / dt, speed)
    remainder = jnp.where(on, counts - pulses, 0.0)
    return state._replace(remainder=remainder), speed + params.noise_sigma * z[0]

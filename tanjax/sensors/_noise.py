"""Noise streams and the exactly discretised first-order Gauss-Markov process.

Every sensor model takes its standard-normal draws `z` as an argument. `noise_block` draws
them from a track's stream key with a counter-based generator, Philox4x32-10 (Salmon et
al. 2011, "Parallel random numbers: as easy as 1, 2, 3"), whose counter is the sample
index k: a track's noise depends only on its key and on k, never on the batch size, the
chunking of tracks, the number of devices, or how the time axis is cut into blocks.
The normals are made in float32 and widened to float64 (the noise needs no more than 24
bits; XLA's float32 sin and cos are slow on CPU, hence `_cos_sin`).
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

G0 = 9.80665  # standard gravity (m/s^2): the g of mg, ug and "per g" in data sheets
DEG = jnp.pi / 180.0

_PHILOX_M = (np.uint64(0xD2511F53), np.uint64(0xCD9E8D57))
_PHILOX_W = (np.uint32(0x9E3779B9), np.uint32(0xBB67AE85))


def philox4x32(counter, key):
    """Philox4x32-10 of counter words (c0, c1, c2, c3) and key words (k0, k1) (uint32,
    broadcast together) -> four uint32 words. Ten rounds of

        (c0, c1, c2, c3) <- (hi(M1 c2) ^ c1 ^ k0, lo(M1 c2), hi(M0 c0) ^ c3 ^ k1, lo(M0 c0)),

    hi, lo the halves of the 64-bit product, the key bumped by (W0, W1) between rounds.
    """
    c0, c1, c2, c3 = (jnp.asarray(c, jnp.uint32) for c in counter)
    k0, k1 = (jnp.asarray(k, jnp.uint32) for k in key)
    for i in range(10):
        if i:
            k0, k1 = k0 + _PHILOX_W[0], k1 + _PHILOX_W[1]
        p0 = c0.astype(jnp.uint64) * _PHILOX_M[0]
        p1 = c2.astype(jnp.uint64) * _PHILOX_M[1]
        c0, c1, c2, c3 = (
            (p1 >> 32).astype(jnp.uint32) ^ c1 ^ k0,
            p1.astype(jnp.uint32),
            (p0 >> 32).astype(jnp.uint32) ^ c3 ^ k1,
            p0.astype(jnp.uint32),
        )
    return c0, c1, c2, c3


def _cos_sin(m):
    """(cos t, sin t) in float32 for t = 2 pi m 2^-24 - pi/4, m 24-bit integers (uint32).

    The quadrant q = m >> 22 is exact; on phi = t - q pi/2 in [-pi/4, pi/4) the Taylor
    polynomials of degree 8 (cos) and 9 (sin) err by < 2.5e-8, below float32 resolution.
    """
    q = m >> 22
    phi = ((m & 0x3FFFFF).astype(jnp.float32) * 2.0**-22 - 0.5) * (np.pi / 2)
    x = phi * phi
    c = 1.0 + x * (-1 / 2 + x * (1 / 24 + x * (-1 / 720 + x * (1 / 40320))))
    s = phi + phi * x * (-1 / 6 + x * (1 / 120 + x * (-1 / 5040 + x * (1 / 362880))))
    odd, upper = (q & 1) == 1, q >= 2  # rotate by q quarter turns
    c, s = jnp.where(odd, -s, c), jnp.where(odd, c, s)
    return jnp.where(upper, -c, c), jnp.where(upper, -s, s)


def _box_muller(a, b):
    """Two independent standard normals (r cos t, r sin t) (float32) from uint32 words a, b.

    r = sqrt(-2 ln u), u = (m_a + 1) 2^-24 in (0, 1] from the top 24 bits m_a of a (never
    0, so the normals are truncated at r <= sqrt(48 ln 2) = 5.77: probability 2^-24 = 6e-8
    of a radius beyond); t = 2 pi m_b 2^-24 - pi/4 from the top 24 bits of b.
    """
    u = ((a >> 8).astype(jnp.float32) + 1.0) * 2.0**-24
    r = jnp.sqrt(-2.0 * jnp.log(u))
    c, s = _cos_sin(b >> 8)
    return r * c, r * s


def _once(words):
    """The uint32 arrays `words` (one shape) as the outputs of one XLA fusion, a variadic
    reduce (XOR with zeros over a dummy axis): XLA on CPU has no multi-output loop fusion,
    and each consumer of a Philox word would otherwise recompute all ten rounds (4x)."""
    stacked = tuple(jnp.stack([w, jnp.zeros_like(w)]) for w in words)
    xor = lambda a, b: tuple(x ^ y for x, y in zip(a, b))
    return jax.lax.reduce(stacked, (np.uint32(0),) * len(words), xor, (0,))


@partial(jax.jit, static_argnums=(2, 3))
def noise_block(key, first, n, dim):
    """Standard normals [n, dim] (float64) for samples first .. first + n - 1 of the stream
    `key`; `first` may be traced.

    Sample k has the normals z_k[0], z_k[1], ... of which row k - first holds the first dim:
    with x[4 j + l] = word l of Philox4x32-10 at counter (k, j, 0, 0) under the key's two
    32-bit words (`jax.random.key_data`), (z_k[2 p], z_k[2 p + 1]) = Box-Muller(x[2 p],
    x[2 p + 1]). So z_k is a function of the key and of k (< 2^32: 497 days at 100 Hz)
    alone, and its first columns are the same whatever dim is drawn. (Jitted, so that a
    call outside jit rounds the float32 polynomials as the compiled engine does.)
    """
    k0, k1 = jax.random.key_data(key)
    blocks = -(-dim // 4)
    k = (first + jnp.arange(n)).astype(jnp.uint32)
    # Words [blocks, n]: the samples on the minor axis, along which XLA vectorises the reduce.
    x = philox4x32((k, jnp.arange(blocks, dtype=jnp.uint32)[:, None], 0, 0), (k0, k1))
    x = jnp.stack(_once(jnp.broadcast_arrays(*x)), -1).transpose(1, 0, 2).reshape(n, 2 * blocks, 2)
    z = jnp.stack(_box_muller(x[..., 0], x[..., 1]), -1).reshape(n, 4 * blocks)
    return z[:, :dim].astype(jnp.float64)


def gauss_markov(x, z, sigma, tau, dt):
    """One exact step of dx/dt = -x / tau + w, stationary standard deviation sigma:

    x(t + dt) = phi x(t) + sigma sqrt(1 - phi^2) z,   phi = exp(-dt / tau).
    """
    r = jnp.asarray(dt, float) / tau  # tau = 0 gives white noise, tau = inf a constant
    return jnp.exp(-r) * x + sigma * jnp.sqrt(-jnp.expm1(-2.0 * r)) * z

"""Noise streams: Philox4x32-10 against Random123's known answers and a NumPy reference,
the Box-Muller normals against a float64 reference, the stream's dependence on the key
and the sample index only, and the statistics of many samples against the normal law.

Statistical tolerances: N independent standard normals give a sample mean with standard
error 1 / sqrt(N), a sample variance 1 +- sqrt(2 / N), skewness 0 +- sqrt(6 / N), excess
kurtosis 0 +- sqrt(24 / N), and a correlation between independent series 0 +- 1 / sqrt(N).
Each check allows 5 standard errors (a false failure rate of 6e-7 per check).
"""

import jax
import numpy as np
import pytest
from scipy import special, stats

from tanjax.sensors import noise_block
from tanjax.sensors._noise import philox4x32

# Random123 tests/kat_vectors, the "philox4x32 10" lines: counter (4 words), key (2 words),
# expected output (4 words).
KAT = [
    (
        (0x00000000, 0x00000000, 0x00000000, 0x00000000),
        (0x00000000, 0x00000000),
        (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8),
    ),
    (
        (0xFFFFFFFF, 0xFFFFFFFF, 0xFFFFFFFF, 0xFFFFFFFF),
        (0xFFFFFFFF, 0xFFFFFFFF),
        (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD),
    ),
    (
        (0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344),
        (0xA4093822, 0x299F31D0),
        (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1),
    ),
]


def _philox_numpy(counter, key):
    """Philox4x32-10 with Python integers, as Random123 writes it: the key is bumped before
    every round but the first; mulhilo(M, x) = (M x >> 32, M x mod 2^32)."""
    mask = 0xFFFFFFFF
    c0, c1, c2, c3 = (int(c) for c in counter)
    k0, k1 = (int(k) for k in key)
    for r in range(10):
        if r > 0:
            k0, k1 = (k0 + 0x9E3779B9) & mask, (k1 + 0xBB67AE85) & mask
        p0, p1 = 0xD2511F53 * c0, 0xCD9E8D57 * c2
        c0, c1, c2, c3 = (p1 >> 32) ^ c1 ^ k0, p1 & mask, (p0 >> 32) ^ c3 ^ k1, p0 & mask
    return c0, c1, c2, c3


def _normals_reference(key_words, k, dim):
    """Sample k's first dim normals in float64 from the NumPy Philox words."""
    words = [w for j in range(-(-dim // 4)) for w in _philox_numpy((k, j, 0, 0), key_words)]
    z = []
    for a, b in zip(words[0::2], words[1::2]):
        r = np.sqrt(-2.0 * np.log(((a >> 8) + 1) * 2.0**-24))
        t = 2 * np.pi * (b >> 8) * 2.0**-24 - np.pi / 4
        z += [r * np.cos(t), r * np.sin(t)]
    return np.array(z[:dim])


@pytest.mark.parametrize("counter, key, expected", KAT)
def test_philox_known_answers(counter, key, expected):
    assert _philox_numpy(counter, key) == expected
    out = jax.jit(philox4x32)(tuple(np.uint32(c) for c in counter), tuple(np.uint32(k) for k in key))
    assert tuple(int(w) for w in out) == expected


def test_philox_matches_reference_on_random_inputs():
    rng = np.random.default_rng(0)
    counters = rng.integers(0, 2**32, (200, 4), dtype=np.uint64).astype(np.uint32)
    keys = rng.integers(0, 2**32, (200, 2), dtype=np.uint64).astype(np.uint32)
    out = np.stack(jax.jit(philox4x32)(tuple(counters.T), tuple(keys.T)), -1)
    expected = np.array([_philox_numpy(c, k) for c, k in zip(counters, keys)], dtype=np.uint32)
    np.testing.assert_array_equal(out, expected)


def test_normals_match_float64_reference():
    # The float32 Box-Muller against the same formula in float64 from the NumPy words:
    # float32 rounding (2^-24 = 6e-8 relative per operation, about ten operations, and
    # ln u with an absolute error of a few 1e-8 near u = 1) bounds the difference by
    # 1e-6 (1 + |z|); the measured maximum is 2.6e-7.
    key = jax.random.key(42)
    dim, first, n = 7, 1000, 64
    z = np.asarray(noise_block(key, first, n, dim))
    words = tuple(int(w) for w in jax.random.key_data(key))
    ref = np.stack([_normals_reference(words, first + i, dim) for i in range(n)])
    assert z.dtype == np.float64 and z.shape == (n, dim)
    np.testing.assert_allclose(z, ref, rtol=1e-6, atol=1e-6)


def test_rows_depend_only_on_key_and_sample_index():
    # Bit for bit: row i of a block starting at `first` is sample first + i drawn alone,
    # or in another block, or inside a vmapped program over a batch of keys, and a
    # narrower draw is the leading columns of a wider one.
    keys = jax.random.split(jax.random.key(3), 5)
    z = np.asarray(noise_block(keys[2], 37, 20, 6))
    for i in (0, 7, 19):
        np.testing.assert_array_equal(z[i], noise_block(keys[2], 37 + i, 1, 6)[0])
    np.testing.assert_array_equal(z[5:], noise_block(keys[2], 42, 15, 6))
    batch = jax.jit(jax.vmap(lambda k, f: noise_block(k, f + 30, 20, 6), (0, None)))(keys, 7)
    np.testing.assert_array_equal(batch[2], z)
    np.testing.assert_array_equal(np.asarray(noise_block(keys[2], 37, 20, 18))[:, :6], z)
    np.testing.assert_array_equal(np.asarray(noise_block(keys[2], 37, 20, 3)), z[:, :3])
    # Legacy uint32[2] keys (the engine's) give the stream of the typed key with those words.
    legacy = jax.random.key_data(keys[2])
    np.testing.assert_array_equal(noise_block(legacy, 37, 20, 6), z)


def test_different_keys_give_independent_streams():
    # The streams of two tracks x three sensors, derived as the engine does (fold_in of the
    # seed's key by track, then by stream), share no value at any position, and their
    # normals are uncorrelated: 5 / sqrt(n) for n = 60000 pairs.
    root = jax.random.key(11)
    keys = [jax.random.fold_in(jax.random.fold_in(root, t), s) for t in range(2) for s in range(3)]
    z = np.stack([np.asarray(noise_block(k, 0, 10000, 6)).ravel() for k in keys])
    for a in range(len(keys)):
        for b in range(a):
            assert not np.any(z[a] == z[b])
            assert abs(np.corrcoef(z[a], z[b])[0, 1]) < 5 / np.sqrt(z.shape[1])


@pytest.fixture(scope="module")
def many():
    """250000 samples x 8 columns (two Philox blocks per sample) from one stream."""
    return np.asarray(noise_block(jax.random.key(2024), 12345, 250000, 8))


def test_moments(many):
    z = many.ravel()
    n = z.size
    assert abs(z.mean()) < 5 / np.sqrt(n)
    assert abs(z.var() - 1) < 5 * np.sqrt(2 / n)
    assert abs(stats.skew(z)) < 5 * np.sqrt(6 / n)
    assert abs(stats.kurtosis(z)) < 5 * np.sqrt(24 / n)
    for col in many.T:  # each column on its own: n = 250000
        assert abs(col.mean()) < 5 / np.sqrt(col.size) and abs(col.var() - 1) < 5 * np.sqrt(2 / col.size)


def test_no_correlation_across_columns_lags_or_pairs(many):
    # Every pair of columns, each column with itself one sample later, and the squares of
    # the two normals of each Box-Muller pair (independent, so uncorrelated, exactly when
    # the radius and the angle are): 5 / sqrt(n) with n = 250000 rows. 28 + 8 + 4 checks
    # give a false failure rate below 3e-5.
    n, dim = many.shape
    c = np.corrcoef(many.T)
    assert np.max(np.abs(c[np.triu_indices(dim, 1)])) < 5 / np.sqrt(n)
    for col in many.T:
        assert abs(np.corrcoef(col[:-1], col[1:])[0, 1]) < 5 / np.sqrt(n - 1)
    for p in range(dim // 2):
        assert abs(np.corrcoef(many[:, 2 * p] ** 2, many[:, 2 * p + 1] ** 2)[0, 1]) < 5 / np.sqrt(n)


def test_tails_and_distribution_function(many):
    # Tail counts beyond t are binomial(N, p), p = P(|Z| > t) from the normal law: within
    # 5 sqrt(N p (1 - p)). The truncation: |z| <= r <= sqrt(48 ln 2) = 5.77.
    # Kolmogorov-Smirnov against Phi: the 24-bit grid moves the law by < 1e-6, far under
    # the test's resolution at N = 2e6 (p-value above 1e-6 required).
    z = many.ravel()
    n = z.size
    for t in (1.0, 2.0, 3.0, 4.0):
        p = special.erfc(t / np.sqrt(2))
        assert abs(np.sum(np.abs(z) > t) - n * p) < 5 * np.sqrt(n * p * (1 - p)), t
    assert np.max(np.abs(z)) <= np.sqrt(48 * np.log(2)) * (1 + 1e-6)
    assert stats.kstest(z, "norm").pvalue > 1e-6


def test_words_are_uniform(many):
    # The radius uniforms' top 8 bits, recovered from exp(-r^2 / 2) for each pair, fall in
    # 256 bins with chi-square of 255 degrees of freedom: p-value above 1e-6 required.
    r2 = many[:, 0::2] ** 2 + many[:, 1::2] ** 2
    u = np.exp(-r2 / 2).ravel()
    counts = np.bincount(np.minimum((u * 256).astype(int), 255), minlength=256)
    assert stats.chisquare(counts).pvalue > 1e-6
    # and the angles' quadrants (the top 2 bits of the angle word) are equally likely
    t = np.arctan2(many[:, 1::2], many[:, 0::2]).ravel()
    q = np.bincount(((t + np.pi / 4) % (2 * np.pi) // (np.pi / 2)).astype(int), minlength=4)
    assert stats.chisquare(q).pvalue > 1e-6

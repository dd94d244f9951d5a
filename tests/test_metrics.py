"""Monte Carlo statistics against hand-computed values."""

import numpy as np
import pytest

from tanjax import metrics


def test_track_stats_and_summary_by_hand():
    t = np.array([1.0, 2.0, 3.0, 4.0])
    err = np.zeros((3, 4, 3))
    err[0, :, 0] = [10.0, -20.0, 30.0, -40.0]  # converged; |N| mean over t in [2, 4] = 30
    err[1, :, 1] = [0.0, 0.0, 0.0, 3.0]
    err[1, :, 0] = [0.0, 0.0, 0.0, 4.0]  # final horizontal 5
    err[2, 3, 2] = 301.0  # diverged in down at the end
    st = metrics.track_stats(err, t, (2.0, 4.0), divergence_m=300.0)
    assert st.converged.tolist() == [True, True, False]
    np.testing.assert_allclose(st.mean_abs_ned_m[0], [30.0, 0.0, 0.0])
    np.testing.assert_allclose(st.mean_sq_ned_m2[0], [(400 + 900 + 1600) / 3, 0.0, 0.0])
    np.testing.assert_allclose(st.final_horizontal_m, [40.0, 5.0, 0.0])
    s = metrics.summarize(st, (2.0, 4.0))
    assert (s.n_tracks, s.n_converged) == (3, 2)
    # means over the two converged tracks only
    np.testing.assert_allclose(s.mean_abs_error_ned_m, [(30.0 + 4.0 / 3) / 2, (1.0) / 2, 0.0])
    np.testing.assert_allclose(s.rms_error_ned_m[0], np.sqrt(((400 + 900 + 1600) / 3 + 16 / 3) / 2))
    assert s.cep50_m == pytest.approx(5.0)  # median of 40, 5, 0


def test_convergence_window_looks_back():
    t = np.arange(1.0, 11.0)
    err = np.zeros((1, 10, 3))
    err[0, 7, 0] = 500.0  # diverged 3 s before the end, back inside at the end
    assert metrics.track_stats(err, t, (0, 10)).converged[0]
    assert not metrics.track_stats(err, t, (0, 10), convergence_window_s=5.0).converged[0]


def test_cep_quantiles():
    r = np.arange(1.0, 101.0)
    assert metrics.cep(r, 0.5) == pytest.approx(50.5)
    assert metrics.cep(r, 0.9) == pytest.approx(90.1)


def test_empty_window_is_an_error():
    with pytest.raises(ValueError, match="holds no output epoch"):
        metrics.track_stats(np.zeros((1, 3, 3)), np.array([1.0, 2.0, 3.0]), (5.0, 6.0))


def test_fix_error_mean_takes_the_tracks_as_clusters():
    """Exact identities of the cluster-robust standard error: one fix per track gives the
    ordinary s / sqrt(M); a track that repeats one error k times counts as one draw (the
    standard error of the track means, not of the k-fold fixes); rejected slots (NaN errors)
    are left out."""
    rng = np.random.default_rng(0)
    x = rng.normal(0.5, 2.0, (40, 2))
    one = metrics.fix_error_mean(x[:, None, :], np.ones((40, 1), bool))
    np.testing.assert_allclose(one.mean_ne_m, x.mean(axis=0))
    np.testing.assert_allclose(one.se_ne_m, x.std(axis=0, ddof=1) / np.sqrt(40))
    k = 5
    repeated = np.repeat(x[:, None, :], k, axis=1)
    accepted = np.ones((40, k), bool)
    accepted[:, -1] = False  # the last slot rejected everywhere: k - 1 fixes a track
    repeated[:, -1] = np.nan
    many = metrics.fix_error_mean(repeated, accepted)
    assert (many.n_fixes, many.n_tracks) == (40 * (k - 1), 40)
    np.testing.assert_allclose(many.mean_ne_m, x.mean(axis=0))
    np.testing.assert_allclose(many.se_ne_m, one.se_ne_m)  # not one.se / sqrt(k - 1)
    none = metrics.fix_error_mean(np.full((3, 2, 2), np.nan), np.zeros((3, 2), bool))
    assert none.n_fixes == 0 and np.all(np.isnan(none.mean_ne_m))

"""Consistency metrics: bands against scipy, NEES of a correctly specified linear KF (numpy)."""

import chex
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxtma import consistency
from jaxtma.filters import ukf


def _linear_kf_monte_carlo(num_runs, num_samples, seed, cov_scale=1.0):
    """Numpy KF on the CV model with a linear position measurement, truth from the same model.

    Returns per-run NEES and NIS ``(N, T)``; ``cov_scale`` scales the reported covariance
    (1 = consistent).
    """
    rng = np.random.default_rng(seed)
    dt, sw = 1.0, 0.3
    Phi = np.eye(6)
    Phi[3:, :3] = dt * np.eye(3)
    G = np.concatenate([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)])
    Q = sw**2 * G @ G.T
    C = np.concatenate([np.zeros((3, 3)), np.eye(3)], axis=1)
    R = np.diag([25.0, 16.0, 9.0])
    P0 = np.diag([4.0, 4.0, 4.0, 100.0, 100.0, 100.0])
    nees = np.zeros((num_runs, num_samples))
    nis = np.zeros((num_runs, num_samples))
    for n in range(num_runs):
        x_true = rng.multivariate_normal(np.zeros(6), P0)
        x, P = np.zeros(6), P0.copy()
        for k in range(num_samples):
            if k > 0:
                x_true = Phi @ x_true + G @ rng.normal(0.0, sw, 3)
                x, P = Phi @ x, Phi @ P @ Phi.T + Q
                z = C @ x_true + rng.multivariate_normal(np.zeros(3), R)
                S = C @ P @ C.T + R
                K = P @ C.T @ np.linalg.inv(S)
                nu = z - C @ x
                nis[n, k] = nu @ np.linalg.solve(S * cov_scale, nu)
                x = x + K @ nu
                P = (np.eye(6) - K @ C) @ P
            e = x - x_true
            nees[n, k] = e @ np.linalg.solve(P * cov_scale, e)
    return nees, nis


def test_chi2_band_matches_scipy():
    for count, dof in ((1, 6), (50, 6), (200, 3)):
        band = consistency.chi2_band(count, dof, 0.95)
        ref = stats.chi2.ppf([0.025, 0.975], count * dof) / count
        np.testing.assert_allclose(band, ref, rtol=1e-8)
    bands = consistency.chi2_band(np.array([0, 10, 10, 20]), 6)
    chex.assert_shape(bands, (4, 2))
    assert np.all(np.isnan(bands[0]))
    np.testing.assert_allclose(bands[1], bands[2])
    with pytest.raises(ValueError, match="probability"):
        consistency.chi2_band(10, 6, 1.5)


def test_consistent_linear_kf_inside_band():
    nees, nis = _linear_kf_monte_carlo(100, 120, seed=0)
    mask = np.ones_like(nees, dtype=bool)
    nis_mask = mask.copy()
    nis_mask[:, 0] = False
    c = consistency.summarise(nees, mask, nis, nis_mask, first_sample=1)
    # About 5 % of samples outside a 95 % band; allow for the sample-to-sample correlation.
    assert c.nees_outside <= 0.12, c.nees_outside
    assert c.nis_outside <= 0.12, c.nis_outside
    assert abs(np.mean(c.anees) - 6.0) < 0.3
    assert abs(np.mean(c.anis[1:]) - 3.0) < 0.15
    assert c.nis_count[0] == 0 and np.isnan(c.nis_band[0]).all()


def test_overconfident_filter_is_flagged():
    nees, nis = _linear_kf_monte_carlo(60, 60, seed=1, cov_scale=0.6)
    mask = np.ones_like(nees, dtype=bool)
    c = consistency.summarise(nees, mask, nis, mask, first_sample=2)
    assert c.nees_outside > 0.8
    assert c.nis_outside > 0.8


def test_histories_match_numpy_and_mask():
    rng = np.random.default_rng(2)
    T = 5
    A = rng.normal(size=(T, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(6)
    x = rng.normal(size=(T, 6))
    truth = rng.normal(size=(T, 6))
    valid = np.array([False, True, True, True, False])
    est = ukf.Estimates(
        jnp.asarray(np.where(valid[:, None], x, 0.0)),
        jnp.asarray(np.where(valid[:, None, None], P, 0.0)),
    )
    out = np.asarray(consistency.nees_history(jnp.asarray(truth), est, jnp.asarray(valid)))
    ref = np.array([(x[k] - truth[k]) @ np.linalg.solve(P[k], x[k] - truth[k]) for k in range(T)])
    np.testing.assert_allclose(out[valid], ref[valid], rtol=1e-10)
    np.testing.assert_array_equal(out[~valid], 0.0)

    S = P[:, :3, :3]
    nu = rng.normal(size=(T, 3))
    fused = valid
    info = ukf.StepInfo(
        innovation=jnp.asarray(np.where(fused[:, None], nu, 0.0)),
        innovation_cov=jnp.asarray(np.where(fused[:, None, None], S, np.eye(3))),
        nis=jnp.zeros(T),
        statistic=jnp.zeros(T),
        gate=jnp.zeros(T),
        fused=jnp.asarray(fused),
        initialised=jnp.asarray(valid),
        repaired=jnp.zeros(T, bool),
    )
    out = np.asarray(consistency.nis_history(info))
    ref = np.array([nu[k] @ np.linalg.solve(S[k], nu[k]) for k in range(T)])
    np.testing.assert_allclose(out[fused], ref[fused], rtol=1e-10)
    np.testing.assert_array_equal(out[~fused], 0.0)


def test_float32_histories():
    eye = jnp.broadcast_to(jnp.eye(6, dtype=jnp.float32), (4, 6, 6))
    est = ukf.Estimates(jnp.ones((4, 6), jnp.float32), eye)
    out = consistency.nees_history(jnp.zeros((4, 6), jnp.float32), est, jnp.ones(4, bool))
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), 6.0, rtol=1e-6)


def _outside_reference(values, mask, dof, first_sample):
    """ "% outside" re-implemented with scipy: per-sample average against its chi2 95 % band."""
    count = mask.sum(axis=0)
    avg = np.where(mask, values, 0.0).sum(axis=0) / np.maximum(count, 1)
    lo = stats.chi2.ppf(0.025, count * dof) / np.maximum(count, 1)
    hi = stats.chi2.ppf(0.975, count * dof) / np.maximum(count, 1)
    judged = (np.arange(1, values.shape[1] + 1) >= first_sample) & (count > 0)
    return np.mean(((avg < lo) | (avg > hi))[judged])


def test_outside_counts_from_band_start_by_default():
    # One definition of "% outside": from BAND_START, or the last sample of a shorter run.
    rng = np.random.default_rng(4)
    nees = rng.chisquare(6, size=(4, 80)) * np.linspace(3.0, 1.0, 80)  # overconfident start
    nis = rng.chisquare(3, size=(4, 80))
    mask = np.ones_like(nees, dtype=bool)
    mask[1, 60:] = False  # counts vary by sample
    c = consistency.summarise(nees, mask, nis, mask)
    assert c.first_sample == consistency.BAND_START == 50
    # Independent reference (scipy quantiles); 1e-12: the same float operations in another order.
    ref = _outside_reference(nees, mask, 6, consistency.BAND_START)
    assert c.nees_outside == pytest.approx(ref, rel=1e-12)
    assert c.nis_outside == pytest.approx(_outside_reference(nis, mask, 3, 50), rel=1e-12)
    # The transient before sample 50 is not judged: counted from 1 it is far more.
    assert consistency.summarise(nees, mask, nis, mask, first_sample=1).nees_outside > ref
    short = consistency.summarise(nees[:, :20], mask[:, :20], nis[:, :20], mask[:, :20])
    assert short.first_sample == 20
    assert short.nees_outside == pytest.approx(
        _outside_reference(nees[:, :20], mask[:, :20], 6, 20), rel=1e-12
    )
    assert np.isnan(consistency.fraction_outside(np.ones(3), np.ones((3, 2)), np.zeros(3), 1))

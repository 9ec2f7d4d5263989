"""Posterior Cramér-Rao lower bound (Tichavský, Muravchik & Nehorai recursion) for this problem.

For the linear Gaussian dynamics of eqs. 1-2 with additive noise and the nonlinear
measurement ``z = h(x) + xi`` (eqs. 3-8), the posterior information obeys

    J(k+1) = (Q(k) + Phi(k) J(k)^-1 Phi(k)^T)^-1 + E[H(x_{k+1})^T R^-1 H(x_{k+1})],

with ``H`` the Jacobian of ``h`` (eq. 7) at the *true* state and the expectation over the
truths. The known own-ship input ``b`` does not enter. ``J(k)^-1`` bounds the MSE matrix of any
estimator from below; its position and velocity traces are compared with each filter's RMSE.

Choices where the paper is silent:

* The expectation is the average over a batch of Monte Carlo truths ``(N, T, 6)``.
* Initial information at the filters' first estimate (sample 2): the average over the truths
  of the inverse of the two-point initialisation covariance
  (:func:`jaxtma.filters.ukf.initial_state`'s covariance evaluated at the true range, bearing
  and elevation of samples 1 and 2). That covariance is exactly the information of two noisy
  position fixes with no velocity prior
  (no process noise over the first interval), i.e. the data-only bound of the first two
  samples up to the linearisation of the polar-to-Cartesian conversion.
* Q is the model Q for ``sigma_w`` (the filters' nominal Q, not inflated): on matched truths
  (``sigma_accel = sigma_w``) it is the bound; on the deterministic scenarios it is the bound
  of the model the filters assume, reported, not targeted.
* Numerics: the recursion runs on the covariance ``B = J^-1`` with the Woodbury-free identity
  ``(A^-1 + M)^-1 = (I + A M)^-1 A`` (``A = Phi B Phi^T + Q`` the predicted bound, ``M`` the
  expected measurement information), by ``solve``: no covariance is inverted inside the
  recursion. ``I + A M`` is similar to ``I + M^1/2 A M^1/2``, whose eigenvalues are >= 1, so
  the solve is well conditioned; the result is symmetrised. This is the Kalman covariance
  update ``(I - K H) A`` written without a gain, so on a linear measurement the bound equals the
  Kalman filter's covariance. The one place an inverse is needed is the initial information:
  to *average* information over truths one needs the matrices themselves, so each initial
  covariance is inverted by ``cho_solve`` against the identity (symmetric positive definite,
  condition number about 1e4 here; Cholesky is the backward-stable way), and the average is
  turned back into a covariance the same way.
* Samples before the first estimate (sample 1) carry zeros and ``defined = False``, like
  :class:`jaxtma.filters.Estimates` before initialisation.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtma import geometry, models
from jaxtma.filters import scaffold

__all__ = ["Bound", "expected_information", "initial_information", "recursion", "posterior_crlb"]


class Bound(NamedTuple):
    """Posterior CRLB per sample.

    Attributes:
        cov: ``(T, 6, 6)`` lower bound on the MSE matrix ``J^-1`` (zeros where undefined).
        position: ``(T,)`` ``sqrt(trace)`` of its position block (m).
        velocity: ``(T,)`` ``sqrt(trace)`` of its velocity block (m/s).
        defined: ``(T,)`` bool, the bound exists at this sample (from sample 2 on).
    """

    cov: jax.Array
    position: jax.Array
    velocity: jax.Array
    defined: jax.Array


def _chol_inverse(A):
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    inv = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A, lower=True), eye)
    return 0.5 * (inv + inv.T)


def expected_information(true_states, R, jacobian=models.measurement_jacobian):
    """``E[H^T R^-1 H]`` over truths.

    Args:
        true_states: ``(N, T, 6)`` true states.
        R: ``(3, 3)`` measurement-noise covariance.
        jacobian: ``(6,) -> (3, 6)`` measurement Jacobian.

    Returns:
        ``(T, 6, 6)``.
    """
    chol = jax.scipy.linalg.cho_factor(R, lower=True)

    def info(x):
        H = jacobian(x)
        return H.T @ jax.scipy.linalg.cho_solve(chol, H)

    return jnp.mean(jax.vmap(jax.vmap(info))(true_states), axis=0)


def initial_information(true_states, dt, R):
    """Average inverse of the two-point initialisation covariance at the true polar values.

    Args:
        true_states: ``(N, T, 6)``; samples 1 and 2 (indices 0 and 1) are used.
        dt: scalar interval between samples 1 and 2.
        R: ``(3, 3)`` measurement noise.

    Returns:
        ``(6, 6)`` information at sample 2.
    """
    zero = jnp.zeros(3, R.dtype)

    def one(state):
        _, P = scaffold.two_point(
            zero, _polar_cov(state[0, 3:], R), zero, _polar_cov(state[1, 3:], R), zero, dt
        )
        return _chol_inverse(P)

    return jnp.mean(jax.vmap(one)(true_states), axis=0)


def _polar_cov(r, R):
    """Cartesian covariance of a polar fix at relative position ``r`` (as the filter's)."""
    rng, b, e = geometry.cartesian_to_polar(r)
    return scaffold.polar_to_cartesian_with_cov(jnp.stack([rng, b, e]), R)[1]


def recursion(initial_cov, dts, sigma_w, measurement_info):
    """Covariance form of the Tichavský recursion.

    Args:
        initial_cov: ``(6, 6)`` bound at the first sample of the recursion.
        dts: ``(K,)`` intervals to each following sample.
        sigma_w: white-acceleration std of the model Q (m/s^2).
        measurement_info: ``(K, 6, 6)`` ``E[H^T R^-1 H]`` at each following sample.

    Returns:
        ``(K, 6, 6)`` bound at the following samples.
    """
    n = initial_cov.shape[-1]
    eye = jnp.eye(n, dtype=initial_cov.dtype)

    def step(B, inputs):
        dt, M = inputs
        Phi = models.transition_matrix(dt)
        A = Phi @ B @ Phi.T + models.process_noise(dt, sigma_w)
        A = 0.5 * (A + A.T)
        B_new = jnp.linalg.solve(eye + A @ M, A)
        B_new = 0.5 * (B_new + B_new.T)
        return B_new, B_new

    _, out = jax.lax.scan(step, initial_cov, (dts, measurement_info))
    return out


def posterior_crlb(true_states, time, sigma_w, sigma_range, sigma_bearing, sigma_elevation):
    """Posterior CRLB per sample over a batch of Monte Carlo truths.

    Args:
        true_states: ``(N, T, 6)`` true states (``Truth.state`` stacked over runs), or
            ``(T, 6)`` for a single truth.
        time: ``(T,)`` sample times (common to the runs; intervals may be uneven).
        sigma_w: model white-acceleration std (m/s^2).
        sigma_range: range measurement noise std (m).
        sigma_bearing: bearing measurement noise std (rad).
        sigma_elevation: elevation measurement noise std (rad).

    Returns:
        :class:`Bound` with leading axis ``T``; the bound starts at sample 2 (the first
        estimate).
    """
    true_states = jnp.asarray(true_states)
    if true_states.ndim == 2:
        true_states = true_states[None]
    dtype = true_states.dtype
    time = jnp.asarray(time, dtype)
    R = models.measurement_noise(
        *(jnp.asarray(s, dtype) for s in (sigma_range, sigma_bearing, sigma_elevation))
    )
    sigma_w = jnp.asarray(sigma_w, dtype)
    T = true_states.shape[1]
    J0 = initial_information(true_states, time[1] - time[0], R)
    B0 = _chol_inverse(J0)
    M = expected_information(true_states[:, 2:], R)
    rest = recursion(B0, jnp.diff(time)[1:], sigma_w, M)
    cov = jnp.concatenate([jnp.zeros((1, 6, 6), dtype), B0[None], rest], axis=0)
    defined = jnp.arange(T) >= 1
    diag = jnp.diagonal(cov, axis1=-2, axis2=-1)
    return Bound(
        cov=cov,
        position=jnp.sqrt(jnp.sum(diag[:, 3:], axis=-1)),
        velocity=jnp.sqrt(jnp.sum(diag[:, :3], axis=-1)),
        defined=defined,
    )

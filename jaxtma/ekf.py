"""Extended Kalman filter baseline with the same detector, in the same scan as the UKF.

The paper names the EKF as one of the filters it improves on. This module differs from
:mod:`jaxtma.ukf` only in the measurement update: the innovation covariance and gain come from
the Jacobian of ``h`` (paper eq. 7, :func:`jaxtma.models.measurement_jacobian`) at the
prediction instead of from sigma points. Initialisation, closed-form prediction, NaN handling,
uneven intervals and the sliding-window detector (full / bearing / off; hard / soft /
straight-through gates; ``min_on``) are the UKF's own code, shared through
:func:`jaxtma.ukf.make_filter`, so the two filters differ in nothing else.

Update (glossary as in :mod:`jaxtma.ukf`; ``H`` the ``(3, 6)`` Jacobian at the prediction):

* ``y_hat = h(x)``, ``nu = z - y_hat`` (bearing wrapped), ``S = H P H^T + R`` symmetrised.
* ``K = P H^T S^-1`` by Cholesky solve, ``x += K nu``.
* ``P -= K S K^T``, symmetrised; if that is not positive definite (float32, extreme geometry)
  the Joseph form ``(I - K H) P (I - K H)^T + K R K^T`` is used, and if that also fails the
  covariance update is skipped. Every repair is counted in ``StepInfo.repaired``, as in the UKF.
* A ``jacobian`` other than eq. 7 may be passed to :func:`update` (tests use a linear
  measurement to compare with an exact Kalman filter); ``None`` means ``jax.jacfwd(measure)``
  for a custom ``measure`` and eq. 7 for the default one.
* Importing this module registers ``run_filter`` with the Monte Carlo engine as ``"ekf"``
  (``montecarlo.run(..., filter="ekf")``, reference backend).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxtma import geometry, models, ukf
from jaxtma.params import FilterConfig, FilterParams
from jaxtma.scenario import Measurements

__all__ = ["update", "run_filter"]


def _symmetrise(A):
    return 0.5 * (A + jnp.swapaxes(A, -1, -2))


def _is_pd(A):
    return jnp.all(jnp.isfinite(jnp.linalg.cholesky(A)))


def update(x, P, z, params: FilterParams, measure=models.measure, jacobian=None):
    """Extended Kalman measurement update.

    Args:
        x: ``(6,)`` predicted state; P: ``(6, 6)`` predicted covariance.
        z: ``(3,)`` measurement ``[R, B, E]`` (bearing is component 1 and is wrapped).
        params: filter parameters (``sigma_range``, ``sigma_bearing``, ``sigma_elevation``).
        measure: measurement function ``(6,) -> (3,)``.
        jacobian: its Jacobian ``(6,) -> (3, 6)``; ``None`` picks eq. 7 for the default
            ``measure`` and ``jax.jacfwd(measure)`` otherwise.

    Returns:
        ``(x_new, P_new, innovation, S, repaired)`` as :func:`jaxtma.ukf.update`.
    """
    if jacobian is None:
        jacobian = models.measurement_jacobian if measure is models.measure else jax.jacfwd(measure)
    R = models.measurement_noise(params.sigma_range, params.sigma_bearing, params.sigma_elevation)
    H = jacobian(x)
    y_hat = measure(x)
    nu = z - y_hat
    nu = nu.at[1].set(geometry.wrap_angle(nu[1]))
    PHt = P @ H.T
    S = _symmetrise(H @ PHt + R)
    chol = jax.scipy.linalg.cho_factor(S, lower=True)
    K = jax.scipy.linalg.cho_solve(chol, PHt.T).T
    x_new = x + K @ nu
    P_std = _symmetrise(P - K @ S @ K.T)
    ok = _is_pd(P_std)
    IKH = jnp.eye(x.shape[-1], dtype=x.dtype) - K @ H
    P_joseph = _symmetrise(IKH @ P @ IKH.T + K @ R @ K.T)
    ok_joseph = _is_pd(P_joseph)
    P_new = jnp.where(ok, P_std, jnp.where(ok_joseph, P_joseph, P))
    return x_new, P_new, nu, S, ~ok


_run = ukf.make_filter(update)


def run_filter(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
) -> tuple[ukf.Estimates, ukf.StepInfo]:
    """Run the EKF with manoeuvre detection over one measurement sequence.

    Same signature, initialisation, detector and outputs as :func:`jaxtma.ukf.run_filter`
    (``alpha``, ``beta`` and ``kappa`` are unused).

    Args:
        params: filter parameters (array leaves; differentiable).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: static choices (detector, gate, window, min_on).

    Returns:
        ``(Estimates, StepInfo)``, every leaf with leading axis ``T``; dtype follows
        ``measurements.z``.
    """
    return _run(params, measurements, config)


def _register():
    # The Monte Carlo engine's reference backend looks filters up by name (``filter="ekf"``).
    from jaxtma import montecarlo

    if hasattr(montecarlo, "register_filter"):
        montecarlo.register_filter("ekf", run_filter)


_register()

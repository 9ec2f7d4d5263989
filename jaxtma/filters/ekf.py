"""Extended Kalman filter baseline with the same detector, in the same scan as the UKF.

The paper names the EKF as one of the filters it improves on. This module differs from
:mod:`jaxtma.filters.ukf` only in the measurement update: the innovation covariance and gain
come from the Jacobian of ``h`` (paper eq. 7, :func:`jaxtma.models.measurement_jacobian`) at
the prediction instead of from sigma points. Initialisation, closed-form prediction, NaN
handling, uneven intervals and the sliding-window detector (full / bearing / off; hard / soft /
straight-through gates; ``min_on``) are the shared scaffold
(:class:`jaxtma.filters.scaffold.DetectorFilter`), so the two filters differ in nothing else.

Update (glossary as in :mod:`jaxtma.filters.ukf`; ``H`` the ``(3, 6)`` Jacobian at the
prediction):

* ``y_hat = h(x)``, ``nu = z - y_hat`` (bearing wrapped), ``S = H P H^T + R`` symmetrised.
* ``K = P H^T S^-1`` by Cholesky solve, ``x += K nu``.
* ``P -= K S K^T``, symmetrised, with the counted Joseph repair of
  :func:`jaxtma.filters.scaffold.covariance_update`.
* A ``jacobian`` other than eq. 7 may be passed to :func:`update` (tests use a linear
  measurement to compare with an exact Kalman filter); ``None`` means ``jax.jacfwd(measure)``
  for a custom ``measure`` and eq. 7 for the default one.

:class:`EKF` is the filter value (parameters :class:`jaxtma.params.FilterParams`; ``alpha``,
``beta`` and ``kappa`` are unused); its batched methods ``vmap`` :func:`run_filter`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax

from jaxtma import geometry, models
from jaxtma.detect import FilterConfig
from jaxtma.filters import scaffold
from jaxtma.filters.base import Estimates, StepInfo, value_semantics
from jaxtma.params import FilterParams

if TYPE_CHECKING:
    from jaxtma.scenario import Measurements

__all__ = ["EKF", "update", "run_filter"]


def update(x, P, z, params: FilterParams, measure=models.measure, jacobian=None):
    """Extended Kalman measurement update.

    Args:
        x: ``(6,)`` predicted state.
        P: ``(6, 6)`` predicted covariance.
        z: ``(3,)`` measurement ``[R, B, E]`` (bearing is component 1 and is wrapped).
        params: filter parameters (``sigma_range``, ``sigma_bearing``, ``sigma_elevation``).
        measure: measurement function ``(6,) -> (3,)``.
        jacobian: its Jacobian ``(6,) -> (3, 6)``; ``None`` picks eq. 7 for the default
            ``measure`` and ``jax.jacfwd(measure)`` otherwise.

    Returns:
        ``(x_new, P_new, innovation, S, repaired)`` as :func:`jaxtma.filters.ukf.update`.
    """
    if jacobian is None:
        jacobian = models.measurement_jacobian if measure is models.measure else jax.jacfwd(measure)
    R = scaffold.measurement_noise(params)
    H = jacobian(x)
    y_hat = measure(x)
    nu = z - y_hat
    nu = nu.at[1].set(geometry.wrap_angle(nu[1]))
    PHt = P @ H.T
    S = scaffold.symmetrise(H @ PHt + R)
    chol = jax.scipy.linalg.cho_factor(S, lower=True)
    K = jax.scipy.linalg.cho_solve(chol, PHt.T).T
    x_new = x + K @ nu
    P_new, repaired = scaffold.covariance_update(P, K, S, H, R)
    return x_new, P_new, nu, S, repaired


def run_filter(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
) -> tuple[Estimates, StepInfo]:
    """Run the EKF with manoeuvre detection over one measurement sequence.

    Same signature, initialisation, detector and outputs as
    :func:`jaxtma.filters.ukf.run_filter`.

    Args:
        params: filter parameters (array leaves; differentiable).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: static choices (detector, gate, window, min_on); an :class:`EKF` value is one.

    Returns:
        ``(Estimates, StepInfo)``, every leaf with leading axis ``T``; dtype follows
        ``measurements.z``.
    """
    return scaffold.run_detector_filter(update, params, measurements, config)


@value_semantics
class EKF(scaffold.DetectorFilter):
    """The EKF baseline with the sliding-window detector, as a filter value.

    Fields and parameters as :class:`jaxtma.filters.UKF`; batched methods ``vmap``
    :func:`run_filter`.
    """

    __slots__ = ()
    kind = "ekf"
    update = staticmethod(update)

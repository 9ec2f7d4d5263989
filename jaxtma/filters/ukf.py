"""Unscented Kalman filter with sliding-window manoeuvre detection (paper Table 1, errata fixed).

This is the readable reference path: one trajectory, one step, ``lax.scan`` over time. The
batch-last fast kernels are tested against it.

Glossary: ``x`` state ``[v, r]`` (6,), ``P`` its covariance; ``Q`` process noise; ``R``
measurement noise; ``X_i`` sigma points; ``Y_i = h(X_i)``; ``y_hat`` predicted measurement;
``Pyy`` (also ``S``) innovation covariance; ``Pxy`` cross covariance; ``G`` gain; ``nu``
wrapped innovation; ``n = 6``.

Algorithm and choices:

* Prediction in closed form, ``x = Phi x + b``, ``P = Phi P Phi^T + Q(dt) * (1 + (f - 1) g)``:
  the dynamics are linear and Q is added after the transform, so the unscented prediction
  (paper eq. 12, sigma points redrawn from the prediction) equals it exactly. Eq. 11's ``S(k)``
  is this process-noise covariance, inflated while a manoeuvre is declared.
* Sigma points redrawn from the prediction (scaled UT, ``lambda = alpha^2 (n + kappa) - n``),
  ``X_0 = x``, ``X_{+-j} = x +- sqrt(n + lambda) L_j`` with ``L`` the Cholesky factor.
* Measurement statistics are centred on the central point: ``d_i = Y_i - Y_0`` (bearing
  wrapped), ``m = sum_i W_i d_i``, ``y_hat = Y_0 + m`` (bearing wrapped),
  ``Pyy = sum_{i>0} W_i d_i d_i^T + (beta - alpha^2) m m^T + R`` and
  ``Pxy = sum_{i>0} W_i (X_i - x) d_i^T``. These are algebraically the textbook sums, but they
  never form the large, cancelling ``W_0`` terms (``W_0 ~ 1 - 1/alpha^2`` for small alpha), and
  ``Pyy`` is positive definite whenever ``beta >= alpha^2``.
* ``G = Pxy Pyy^-1`` by Cholesky solve (the paper's garbled eq. 16); ``x += G nu`` (eq. 17,
  bearing part wrapped); ``P -= G Pyy G^T`` (eq. 18), symmetrised. If the
  updated ``P`` is not positive definite (float32, extreme geometry) it is replaced by the
  Joseph form with the statistically linearised ``H = (P^-1 Pxy)^T``, and if that also fails
  the update of ``P`` is skipped; every repair is counted in ``StepInfo.repaired``.
* Initialisation, missing samples, uneven intervals and the detector are the shared scaffold
  of :mod:`jaxtma.filters.scaffold` and :mod:`jaxtma.detect` (two-point start from the first two
  valid samples, first update at the third; NaN samples predicted through, not fused).
* :class:`UKF` is the filter value: its per-trajectory ``run`` is :func:`run_filter`, its
  batched ``summaries`` and ``histories`` the batch-last kernel of
  :mod:`jaxtma.filters.fast_ukf` (``Vmapped(UKF())`` vmaps :func:`run_filter` instead).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxtma import geometry, models, summary
from jaxtma.detect import FilterConfig
from jaxtma.filters import drivers, scaffold
from jaxtma.filters.base import Estimates, StepInfo, value_semantics
from jaxtma.params import FilterParams

if TYPE_CHECKING:
    from jaxtma.scenario import Measurements

__all__ = [
    "UKF",
    "FilterState",
    "Estimates",
    "StepInfo",
    "sigma_weights",
    "sigma_points",
    "unscented_measurement",
    "predict",
    "update",
    "initial_state",
    "run_filter",
]

N = models.STATE_DIM
#: Scan carry of the UKF (and the EKF): estimate, detector and track bookkeeping.
FilterState = scaffold.DetectorFilterState
predict = scaffold.predict


def sigma_weights(params: FilterParams, n: int = N):
    """Scaled-UT spread and weights.

    Args:
        params: :class:`jaxtma.params.FilterParams` (``alpha``, ``beta``, ``kappa``).
        n: state dimension.

    Returns:
        ``(scale, w, wc0, wm0)``: ``scale = sqrt(n + lambda)``, ``w = 1 / (2 (n + lambda))`` the
        weight of every non-central point, and the central weights ``Wc_0``, ``Wm_0``.
    """
    lam = params.alpha**2 * (n + params.kappa) - n
    wm0 = lam / (n + lam)
    wc0 = wm0 + (1.0 - params.alpha**2 + params.beta)
    return jnp.sqrt(n + lam), 0.5 / (n + lam), wc0, wm0


def sigma_points(x, P, scale):
    """Closed-form sigma points ``[x, x + scale L, x - scale L]``.

    Args:
        x: ``(n,)`` mean.
        P: ``(n, n)`` covariance (positive definite; ``L`` its Cholesky factor).
        scale: the spread ``sqrt(n + lambda)`` (:func:`sigma_weights`).

    Returns:
        ``(2n + 1, n)`` sigma points, the central one first.
    """
    L = jnp.linalg.cholesky(P)
    offsets = scale * L.T  # rows are the columns of L
    return jnp.concatenate([x[None], x[None] + offsets, x[None] - offsets], axis=0)


def unscented_measurement(x, P, params: FilterParams, measure=models.measure):
    """Unscented transform of ``h`` about the prediction, centred on the central point.

    Args:
        x: ``(n,)`` predicted state.
        P: ``(n, n)`` predicted covariance.
        params: filter parameters (alpha, beta, kappa).
        measure: measurement function ``(n,) -> (3,)`` (bearing is component 1).

    Returns:
        ``(y_hat, Pyy_without_R, Pxy)`` of shapes ``(3,)``, ``(3, 3)``, ``(n, 3)``.
    """
    n = x.shape[-1]
    scale, w, _, _ = sigma_weights(params, n)
    X = sigma_points(x, P, scale)
    Y = jax.vmap(measure)(X)
    d = Y[1:] - Y[0]
    d = d.at[:, 1].set(geometry.wrap_angle(d[:, 1]))
    m = w * jnp.sum(d, axis=0)
    y_hat = Y[0] + m
    y_hat = y_hat.at[1].set(geometry.wrap_angle(y_hat[1]))
    Pyy = w * d.T @ d + (params.beta - params.alpha**2) * jnp.outer(m, m)
    Pxy = w * (X[1:] - x).T @ d
    return y_hat, Pyy, Pxy


def update(x, P, z, params: FilterParams, measure=models.measure):
    """Unscented measurement update.

    Args:
        x: ``(6,)`` predicted state.
        P: ``(6, 6)`` predicted covariance.
        z: ``(3,)`` measurement ``[R, B, E]``.
        params: filter parameters.
        measure: measurement function.

    Returns:
        ``(x_new, P_new, innovation, Pyy, repaired)``. The Joseph repair uses the
        statistically linearised ``H = (P^-1 Pxy)^T``.
    """
    R = scaffold.measurement_noise(params)
    y_hat, Pyy, Pxy = unscented_measurement(x, P, params, measure)
    Pyy = scaffold.symmetrise(Pyy + R)
    nu = z - y_hat
    nu = nu.at[1].set(geometry.wrap_angle(nu[1]))
    chol_yy = jax.scipy.linalg.cho_factor(Pyy, lower=True)
    G = jax.scipy.linalg.cho_solve(chol_yy, Pxy.T).T
    x_new = x + G @ nu
    H = jnp.linalg.solve(P, Pxy).T
    P_new, repaired = scaffold.covariance_update(P, G, Pyy, H, R)
    return x_new, P_new, nu, Pyy, repaired


def initial_state(z1, z2, observer1, observer2, dt, params: FilterParams):
    """Two-point initialisation.

    Args:
        z1: ``(3,)`` first valid measurement ``[R, B, E]``.
        z2: ``(3,)`` second valid measurement.
        observer1: ``(3,)`` observer position at the first (m).
        observer2: ``(3,)`` observer position at the second (m).
        dt: interval between them (s).
        params: :class:`jaxtma.params.FilterParams` (the measurement noise).

    Returns:
        ``(x (6,), P (6, 6))`` at the second sample.
    """
    R = scaffold.measurement_noise(params)
    r1, P1 = scaffold.polar_to_cartesian_with_cov(z1, R)
    r2, P2 = scaffold.polar_to_cartesian_with_cov(z2, R)
    return scaffold.two_point(r1, P1, r2, P2, observer2 - observer1, dt)


def run_filter(
    params: FilterParams,
    measurements: Measurements,
    config: FilterConfig = FilterConfig(),
    gates=None,
) -> tuple[Estimates, StepInfo]:
    """Run the UKF with manoeuvre detection over one measurement sequence.

    Args:
        params: filter parameters (array leaves; differentiable).
        measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position (T, 3)``.
        config: static choices (detector, gate, window, min_on, ...); a :class:`UKF` value is
            one.
        gates: optional ``(T,)`` external gate sequence: ``gates[k]`` replaces the detector's
            decision after sample ``k`` (it drives the prediction into ``k + 1``). Required
            when ``config.gate_source == "truth"`` (build it with
            :func:`jaxtma.detect.clairvoyant_gates`).

    Returns:
        ``(Estimates, StepInfo)``, every leaf with leading axis ``T``. The dtype follows
        ``measurements.z``.
    """
    return scaffold.run_detector_filter(update, params, measurements, config, gates)


@value_semantics
class UKF(scaffold.DetectorFilter):
    """The paper's UKF with the sliding-window NIS detector, as a filter value.

    Fields (static): ``detector`` (``"full"``, ``"bearing"``, ``"off"``), ``gate`` (``"hard"``,
    ``"soft"``, ``"straight_through"``), ``window`` (5) and ``min_on`` (0); parameters:
    :class:`jaxtma.params.FilterParams`. ``run`` is :func:`run_filter`; ``summaries`` and
    ``histories`` run the batch-last kernel of :mod:`jaxtma.filters.fast_ukf`.
    """

    __slots__ = ()
    kind = "ukf"
    update = staticmethod(update)
    #: The batched methods are the batch-last kernel (:mod:`jaxtma.filters.fast_ukf`), whose
    #: linear algebra is written out elementwise: no LAPACK call.
    host_linalg = False

    @property
    def differentiable(self):
        """``Vmapped(self)``: tuning differentiates the readable reference.

        The batch-last kernel's forward-mode gradients are equal (tested), and at the
        refinement's size (32 trajectories, 3 tangents, float64) a step costs 136 ms against the
        reference's 353 ms. But they take 13.5 s to trace and compile against 6.4 s (0.4.5,
        with the carry tie of :mod:`jaxtma.filters.fast_ukf`; 17.8 s before), so cold the
        kernel pays off only past about 33 steps per compile. A quick study's refinement
        takes 10 (the kernel would lose: 14.9 s against 9.9 s by these figures); a full
        study's compiles once for 2 starts of 20 steps (18.9 s against 20.5 s: even, within
        this machine's noise), so the simpler, cheaper-to-compile reference stays. Earlier
        measurement, before the tie: ``jaxtma tune --study quick --filter ukf`` took 86 s to
        refine on the kernel against 31 s on the reference.
        """
        return drivers.Vmapped(self)

    def summaries(
        self, keys, scenarios, params, num_samples: int,
        temperatures=summary.DEFAULT_TEMPERATURES, horizon=None, *,
        random_acceleration: bool = True,
    ) -> summary.TrajectorySummary:  # fmt: skip
        """Simulate and summarise a batch with the batch-last kernel (one compiled scan).

        Args:
            keys: ``(B,)`` trajectory keys.
            scenarios: :class:`jaxtma.scenario.Scenario` with ``(B, ...)`` leaves.
            params: :class:`jaxtma.params.FilterParams` (scalar leaves, one setting for the batch).
            num_samples: ``T``, samples per trajectory (static).
            temperatures: 3 soft-violation temperatures (course rad, speed m/s, elevation rad).
            horizon: optional bound on the samples counted by the soft convergence.
            random_acceleration: whether the truth's random acceleration is simulated (static).

        Returns:
            :class:`jaxtma.summary.TrajectorySummary` with leading axis ``B``.
        """
        from jaxtma.filters import fast_ukf

        return fast_ukf.run_summaries(
            keys, scenarios, params, self, num_samples, temperatures, horizon,
            random_acceleration=random_acceleration,
        )  # fmt: skip

    def histories(self, params, measurements, gates=None):
        """``(Estimates, StepInfo)`` ``(B, T, ...)`` of a batch, by the batch-last kernel.

        Args:
            params: :class:`jaxtma.params.FilterParams` (scalar leaves).
            measurements: :class:`jaxtma.scenario.Measurements` with ``(B, T, ...)`` leaves.
            gates: optional ``(B, T)`` external gates (needed with ``gate_source = "truth"``).

        Returns:
            ``(Estimates, StepInfo)``, every leaf with leading axes ``(B, T)``.
        """
        from jaxtma.filters import fast_ukf

        return fast_ukf.filter_batch(params, measurements, self, gates)

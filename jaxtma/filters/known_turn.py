"""The clairvoyant turn bound: a UKF that is told the target's true turn rate (issue 16).

The inflation bound (``UKF(gate_source="truth")``, :func:`jaxtma.detect.clairvoyant_gates`)
is the best that any schedule of process-noise inflation can do: it knows *when* the target
manoeuvres, but it still predicts straight. A filter with a turn model can beat it. This
module bounds those: :class:`KnownTurnUKF` is the UKF whose prediction from sample ``k - 1``
to ``k`` is the coordinated-turn transition with the **true** turn rate of that interval
(:func:`jaxtma.scenario.turn_rates`: the turn rate during the true turn, 0 elsewhere), and
whose gate, with ``gate_source = "truth"``, is the clairvoyant one (Q multiplied by ``fudge``
from the onset to the end of the manoeuvre plus ``truth_margin`` samples), which covers
what a known turn rate does not: the speed and pitch changes, and the error already built
up at the onset. No filter that must *estimate* the turn can do better on the same runs
than this one with its best ``(fudge, margin, sigma_w)`` chosen on those runs
(:func:`jaxtma.experiments.tuning_study.turn_bound`).

With ``omega`` known, the CT transition is linear in the 6-state CV state, so the prediction
is closed form (``F(omega) P F(omega)^T + Q``, :func:`known_turn_transition`): the exact
moments, no unscented transform, and at ``omega = 0`` the CV model's matrices
(:func:`jaxtma.models.turn_factors` takes the series there). The update, the detector and the
outputs are the UKF's (:func:`jaxtma.filters.scaffold.detector_filter_step`).

The truth reaches the filter as its external inputs: ``(T, 2)``, the gate and the turn rate
of each sample (:meth:`KnownTurnUKF.truth_inputs`, which the drivers call; the gate column is
ignored with ``gate_source = "detector"``, where the filter's own detector decides).
Batching is the vmapped reference.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxtma import models
from jaxtma import scenario as scenario_lib
from jaxtma.filters import scaffold, ukf
from jaxtma.filters.base import Estimates, StepInfo, value_semantics

if TYPE_CHECKING:
    from jaxtyping import Array, ArrayLike, Float  # the test extra; annotations only

    from jaxtma.scenario import Measurements, Scenario

__all__ = ["KnownTurnUKF", "known_turn_transition", "known_turn_predict"]


def known_turn_transition(
    omega: Float[ArrayLike, ""], dt: Float[ArrayLike, ""]
) -> Float[Array, "6 6"]:
    """The CT transition with a known turn rate, as a matrix on the CV state ``[v, r]``.

    ``v' = Rot(omega dt) v`` in the horizontal plane (``vz`` kept), ``r' = r + G(omega) v``
    with ``G = [[S, C, 0], [-C, S, 0], [0, 0, dt]]`` (:func:`jaxtma.models.turn_factors`); the
    own-ship displacement is subtracted apart. Equal to :func:`jaxtma.models.ct_predict_state`
    on the first six states (tested), and to :func:`jaxtma.models.transition_matrix` at
    ``omega = 0``.

    Args:
        omega: scalar turn rate (rad/s; positive: course increasing).
        dt: scalar interval (s).

    Returns:
        ``(6, 6)`` transition matrix.
    """
    cos_a, sin_a, S, C = models.turn_factors(omega, dt)
    dtype = jnp.result_type(cos_a)
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    dt = jnp.asarray(dt, dtype)
    rows = [
        [cos_a, sin_a, zero, zero, zero, zero],
        [-sin_a, cos_a, zero, zero, zero, zero],
        [zero, zero, one, zero, zero, zero],
        [S, C, zero, one, zero, zero],
        [-C, S, zero, zero, one, zero],
        [zero, zero, dt, zero, zero, one],
    ]
    return jnp.stack([jnp.stack(r) for r in rows])


def known_turn_predict(x, P, dt, observer_displacement, omega, sigma_w, q_multiplier):
    """Closed-form prediction with the known turn rate ``omega``.

    Args:
        x: ``(6,)`` state (velocity, then relative position).
        P: ``(6, 6)`` covariance.
        dt: interval (s), scalar.
        observer_displacement: ``(3,)`` observer displacement over ``dt`` (m).
        omega: the interval's turn rate (rad/s), scalar.
        sigma_w: white-acceleration standard deviation (m/s^2), scalar.
        q_multiplier: scalar factor on ``Q`` (the manoeuvre inflation, 1 when off).

    Returns:
        ``(x_pred (6,), P_pred (6, 6))``, ``P_pred`` symmetrised.
    """
    F = known_turn_transition(omega, dt)
    d = observer_displacement
    x_pred = F @ x - jnp.concatenate([jnp.zeros((3,), x.dtype), d.astype(x.dtype)])
    Q = models.process_noise(dt, sigma_w) * q_multiplier
    return x_pred, scaffold.symmetrise(F @ P @ F.T + Q)


@value_semantics
class KnownTurnUKF(scaffold.DetectorFilter):
    """The UKF told the true turn rate (and, with ``gate_source="truth"``, the manoeuvre).

    A bound, not a filter one could field: it needs the truth. Fields and parameters are the
    UKF's (:class:`jaxtma.filters.UKF`, :data:`jaxtma.params.UKF_SCHEMA`); batched methods
    ``vmap`` ``run``. Every driver builds its ``(T, 2)`` truth inputs from the scenario
    (:meth:`truth_inputs`).
    """

    __slots__ = ()
    kind = "known_turn_ukf"
    update = staticmethod(ukf.update)

    @property
    def uses_truth(self) -> bool:
        """Always: the turn rate comes from the truth."""
        return True

    def truth_inputs(self, scen: Scenario, num_samples: int, dtype):
        """``(T, 2)``: the clairvoyant gate (zeros unless ``gate_source="truth"``), the turn rate.

        Args:
            scen: the scenario of one trajectory (its manoeuvre).
            num_samples: ``T``.
            dtype: floating dtype of the inputs.

        Returns:
            ``(T, 2)`` array: column 0 the gate of :func:`jaxtma.detect.clairvoyant_gates`
            (``truth_margin`` samples after the turn), column 1
            :func:`jaxtma.scenario.turn_rates` (rad/s).
        """
        gates = super().truth_inputs(scen, num_samples, dtype)
        if gates is None:
            gates = jnp.zeros((num_samples,), dtype)
        omega = scenario_lib.turn_rates(scen, num_samples).astype(dtype)
        return jnp.stack([gates, omega], axis=-1)

    def step(self, params, state, inputs):
        """One sample: the UKF's step with the known-turn prediction.

        Args:
            params: :class:`jaxtma.params.FilterParams` (scalar leaves, the measurements' dtype).
            state: :class:`jaxtma.filters.scaffold.DetectorFilterState` carry.
            inputs: ``(time, z (3,), observer (3,), truth (2,))``: the sample's gate and the
                turn rate of the interval into it.

        Returns:
            ``(state, (Estimates, StepInfo))`` of this sample.
        """
        time, z, observer, truth = inputs
        omega = truth[1]

        def predict(x, P, dt, displacement, sigma_w, q_multiplier):
            return known_turn_predict(x, P, dt, displacement, omega, sigma_w, q_multiplier)

        step_inputs = (time, z, observer) + ((truth[0],) if self.gate_source == "truth" else ())
        return scaffold.detector_filter_step(
            self.update, self, params, state, step_inputs, predict_fn=predict
        )

    def run(self, params, measurements: Measurements, gates=None) -> tuple[Estimates, StepInfo]:
        """One trajectory, given its truth inputs.

        Args:
            params: :class:`jaxtma.params.FilterParams` (:meth:`make_params`).
            measurements: ``time (T,)``, ``z (T, 3)`` (NaN = missing), ``observer_position
                (T, 3)``.
            gates: the ``(T, 2)`` truth inputs (:meth:`truth_inputs`); required.

        Returns:
            ``(Estimates, StepInfo)``, leading axis ``T``.

        Raises:
            ValueError: without ``gates``, with ``gates`` of another shape, or as the UKF's
                ``run`` (bad params, measurements or configuration).
        """
        if gates is None:
            raise ValueError(
                "KnownTurnUKF needs its truth inputs: pass gates= of shape (T, 2), the gate and "
                "the true turn rate per sample (KnownTurnUKF().truth_inputs(scenario, T, "
                "dtype)); summaries() builds them from the scenario"
            )
        T = measurements.z.shape[0]
        if tuple(jnp.shape(gates)) != (T, 2):
            raise ValueError(f"gates: shape {tuple(jnp.shape(gates))}, allowed ({T}, 2)")
        return scaffold.run_detector_filter(
            self.update, params, measurements, self, gates, step_fn=self.step
        )

    def histories(self, params, measurements, gates=None):
        """``run`` vmapped over a batch.

        Args:
            params: :class:`jaxtma.params.FilterParams` (scalar leaves).
            measurements: :class:`jaxtma.scenario.Measurements` with ``(B, T, ...)`` leaves.
            gates: ``(B, T, 2)`` truth inputs; required.

        Returns:
            ``(Estimates, StepInfo)`` with leading axes ``(B, T)``.
        """
        if gates is None:
            raise ValueError("KnownTurnUKF.histories needs gates= of shape (B, T, 2)")
        return jax.vmap(lambda m, g: self.run(params, m, g))(measurements, gates)

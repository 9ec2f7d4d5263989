"""Statistics of Monte Carlo results: censored percentiles, bank summaries (hand-made cases)."""

import json

import jax
import numpy as np
import pytest

from jaxtma import montecarlo as mc
from jaxtma import stats, summary
from jaxtma.filters import UKF
from jaxtma.params import make_params


def test_censored_percentile_hand_made():
    s = np.array([50.0, 10.0, 40.0, 20.0, 30.0])
    ok = np.ones(5, bool)
    assert stats.censored_percentile(s, ok, 50) == 30.0
    assert stats.censored_percentile(s, ok, 10) == pytest.approx(14.0)  # numpy's linear rule
    assert stats.censored_percentile(s, ok, 90) == pytest.approx(np.percentile(s, 90))
    cens = np.array([True, True, False, True, False])  # 40 and 30 censored: +inf
    assert stats.censored_percentile(s, cens, 50) == 50.0  # sorted 10, 20, 50, inf, inf
    assert stats.censored_percentile(s, cens, 40) == pytest.approx(38.0)  # 20 + 0.6 * 30
    assert stats.censored_percentile(s, cens, 51) is None  # interpolates towards a censored run
    assert stats.censored_percentile(s, cens, 90) is None
    assert stats.censored_percentile(s, np.zeros(5, bool), 0) is None
    assert stats.censored_percentile([], [], 50) is None
    with pytest.raises(ValueError, match="q"):
        stats.censored_percentile(s, ok, 101)


def _hand_result():
    F, n = 1, 4
    z = np.zeros((F, n))
    conv_sample = np.array(
        [[[10, 10, 3, 12], [20, 15, 3, 25], [30, 20, 3, 601], [40, 25, 3, 601]]], np.int32
    )
    converged = np.array([[[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 1, 0]]], bool)
    s = summary.TrajectorySummary(
        convergence_sample=conv_sample,
        converged=converged,
        k0=np.array([[3, 3, 300, 300]], np.int32),
        soft_convergence=np.zeros((F, n, 4)),
        position_rmse=np.array([[1.0, 2.0, np.nan, 3.0]]),
        velocity_rmse=z + 0.5,
        mean_nis=z + 3.0,
        gate_fraction=z + 0.1,
        detection_delay=np.array([[0, 0, 7, 0]], np.int32),
        detected=np.array([[False, False, True, False]]),
        false_alarms=np.array([[1, 0, 2, 0]], np.int32),
        false_alarm_samples=np.array([[100, 100, 50, 50]], np.int32),
        repairs=np.array([[0, 2, 0, 0]], np.int32),
        nonfinite=np.array([[0, 0, 6, 0]], np.int32),
        nees_sum=z + 600.0,
        nees_count=np.full((F, n), 100, np.int32),
        nees_outliers=np.array([[0, 1, 5, 2]], np.int32),
        nees_peak=z + 20.0,
    )
    bank = jax.tree_util.tree_map(lambda v: np.asarray(v)[None], make_params())
    return mc.BankResult(
        summary=s,
        maneuvering=np.array([False, False, True, True]),
        histories=None,
        filter=UKF(),
        bank=bank,
        num_runs=n,
        num_samples=600,
        first_index=0,
        block_size=4,
        num_blocks=1,
        num_devices=1,
        padding_fraction=0.0,
        dtype="float64",
        wall_time_s=0.0,
        compile_time_s=0.0,
    )


def test_summarise_bank_censoring_and_pooling():
    (st,) = stats.summarise_bank(_hand_result())
    t = st["total"]
    assert t["fraction_converged"] == 0.5
    assert t["sample_median"] is None  # sorted 12, 25, inf, inf: median among the censored
    assert t["sample_p10"] == pytest.approx(12.0 + 0.3 * 13.0)
    assert t["delay_p10"] == pytest.approx(9.0 + 0.3 * 13.0)  # delays 9, 22
    assert t["sample_p90"] is None
    c = st["course"]
    assert c["fraction_converged"] == 1.0
    assert c["sample_median"] == 25.0
    # Delays: 10-3, 20-3, 30-300, 40-300 -> -270, -260, 7, 17 -> median (-260 + 7) / 2.
    assert c["delay_median"] == pytest.approx(-126.5)
    assert st["position_rmse_mean"] == pytest.approx(2.0)  # the NaN is left out
    assert st["maneuvering_runs"] == 2 and st["fraction_detected"] == 0.5
    assert st["detection_delay_median"] == 7.0
    assert st["false_alarm_rate"] == pytest.approx(3 / 300)  # pooled, not a mean of rates
    assert st["repairs"] == 2 and st["runs_with_repairs"] == 1
    assert st["nonfinite"] == 6 and st["runs_nonfinite"] == 1
    assert st["params"]["sigma_bearing_deg"] == pytest.approx(0.33)
    json.dumps(st, allow_nan=False)


def test_member_metrics_delays_by_motion_and_empty_counts():
    result = _hand_result()
    m = stats.member_metrics(result, 0)
    # Total delays 12-3, 25-3, 601-300, 601-300 = 9, 22, 301, 301 (the last two censored).
    assert m.delays.n == 4 and m.delays.mean == pytest.approx(158.25)
    assert m.delays.mean_se == pytest.approx(np.std([9, 22, 301, 301], ddof=1) / 2.0)
    assert m.total.delay_mean == m.delays.mean and m.total.sample_mean == pytest.approx(309.75)
    assert m.straight == stats.Delays(
        n=2, mean=15.5, mean_se=pytest.approx(6.5), median=15.5, p90=pytest.approx(20.7),
        p90_at_bound=pytest.approx(20.7), fraction_converged=1.0,
    )  # fmt: skip
    man = m.maneuvering
    assert man.n == 2 and man.mean == 301.0 and man.fraction_converged == 0.0
    assert man.median is None and man.p90 is None and man.p90_at_bound == 301.0
    # Empty counts are None, never 0: no counted samples, no manoeuvring or detected runs.
    s = result.summary._replace(
        false_alarm_samples=np.zeros((1, 4), np.int32), detected=np.zeros((1, 4), bool)
    )
    empty = stats.member_metrics(result._replace(summary=s, maneuvering=np.zeros(4, bool)), 0)
    assert empty.false_alarm_rate is None and empty.fraction_detected is None
    assert empty.detection_delay_median is None and empty.detection_delay_p90 is None
    assert empty.maneuvering == stats.Delays(n=0) and empty.straight.n == 4
    assert empty.maneuvering_runs == 0 and empty.false_alarms == 3
    # summarise_bank is the same metrics as JSON, with the member's parameters.
    (st,) = stats.summarise_bank(result)
    assert {k: v for k, v in st.items() if k != "params"} == stats.as_dict(m)
    assert st["straight"]["p90_at_bound"] == pytest.approx(20.7)
    assert stats.bank_metrics(result) == [m]


def test_compare_summaries_counts_gate_and_discrete_differences():
    a = _hand_result().summary
    b = a._replace(
        gate_fraction=a.gate_fraction + np.array([[0.0, 0.1, 0.0, 0.0]]),
        repairs=a.repairs + np.array([[0, 0, 0, 1]], np.int32),
        position_rmse=a.position_rmse * (1 + 1e-10),
    )
    cmp = stats.compare_summaries(a, b)
    assert cmp["pairs"] == 4
    assert cmp["gate_differences"] == 1  # trajectory 1
    assert cmp["discrete_differences"] == 1  # trajectory 3 (repairs)
    assert cmp["max_rel_diff"] == pytest.approx(1e-10, rel=1e-3)


def test_gap_closed_closed_forms_and_no_gap():
    assert stats.gap_closed(40.0, 20.0, 40.0) == 0.0
    assert stats.gap_closed(40.0, 20.0, 20.0) == 1.0
    assert stats.gap_closed(40.0, 20.0, 30.0) == 0.5
    assert stats.gap_closed(40.0, 20.0, 50.0) == -0.5
    # No gap to close: the bound within 5 % of the default (or worse), or a censored mean.
    assert stats.gap_closed(20.0, 20.0, 19.0) is None
    assert stats.gap_closed(439.0, 437.0, 446.0) is None
    assert stats.gap_closed(40.0, 20.0, None) is None
    assert stats.gap_closed(40.0, 20.0, float("inf")) is None
    assert stats.gap_closed(100.0, 94.0, 97.0) == pytest.approx(0.5)


def test_member_metrics_consistency_fields_against_numpy():
    # Hand-made NEES counts: runs 0, 1 straight, runs 2, 3 manoeuvring (see _hand_result).
    result = _hand_result()
    s = result.summary._replace(
        nees_sum=np.array([[600.0, 900.0, 2000.0, 1000.0]]),
        nees_count=np.array([[100, 150, 100, 50]], np.int32),
        nees_outliers=np.array([[0, 3, 10, 2]], np.int32),
        nees_peak=np.array([[12.0, 30.0, 400.0, 90.0]]),
    )
    m = stats.member_metrics(result._replace(summary=s), 0)
    assert m.anees_straight == pytest.approx((600 + 900) / 250, rel=1e-12)  # pooled, not 6, 6
    assert m.anees_maneuvering == pytest.approx(3000 / 150, rel=1e-12)
    assert m.nees_outlier_fraction == pytest.approx(15 / 400, rel=1e-12)
    assert m.nees_outlier_fraction_straight == pytest.approx(3 / 250, rel=1e-12)
    assert m.nees_outlier_fraction_maneuvering == pytest.approx(12 / 150, rel=1e-12)
    assert m.nees_peak_p99 == pytest.approx(np.percentile([400.0, 90.0], 99), rel=1e-12)
    assert m.nees_peak_p99 == pytest.approx(90.0 + 0.99 * 310.0, rel=1e-12)  # by hand
    (st,) = stats.summarise_bank(result._replace(summary=s))
    assert set(stats.CONSISTENCY_FIELDS) <= set(st)
    # Empty counts are None: no manoeuvring runs, no counted straight samples.
    s0 = s._replace(nees_count=np.array([[0, 0, 100, 50]], np.int32))
    none = stats.member_metrics(result._replace(summary=s0, maneuvering=np.zeros(4, bool)), 0)
    assert none.anees_maneuvering is None and none.nees_peak_p99 is None
    assert none.nees_outlier_fraction_maneuvering is None
    assert none.anees_straight == pytest.approx(4500 / 150, rel=1e-12)
    s1 = s._replace(nees_count=np.zeros((1, 4), np.int32))
    empty = stats.member_metrics(result._replace(summary=s1), 0)
    assert empty.anees_straight is None and empty.nees_outlier_fraction is None

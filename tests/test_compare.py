"""The comparison experiment (jaxtma.experiments.compare): the rows by name, the paired verdict on
hand-made delays, and a tiny run of every filter kind returning values."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families, stats
from jaxtma.experiments import compare
from jaxtma.filters import CTUKF, EKF, IMM, UKF, KnownTurnUKF, MixedIMM


def test_make_rows_one_vocabulary():
    rows = compare.make_rows(compare.DEFAULT_ROWS)
    assert tuple(rows) == compare.DEFAULT_ROWS
    assert rows["ukf-bearing"][0] == UKF(detector="bearing") and rows["imm"][0] == IMM()
    f, p = rows[compare.BOUND_ROW]
    assert f.gate_source == "truth" and f.truth_margin == compare.CLAIRVOYANT_MARGIN
    assert float(p.fudge) == compare.CLAIRVOYANT["fudge"]
    assert compare.REFERENCE_ROW in compare.DEFAULT_ROWS
    f, p = rows["turn-bound"]
    assert isinstance(f, KnownTurnUKF) and f.uses_truth
    assert f.truth_margin == compare.TURN_BOUND_MARGIN
    assert float(p.sigma_w) == compare.TURN_BOUND["sigma_w"]
    turn = compare.make_rows(["ct-ukf", "mixed-imm"])
    assert turn["ct-ukf"][0] == CTUKF() and turn["mixed-imm"][0] == MixedIMM()
    tuned = (EKF(), EKF().default_params())
    assert compare.make_rows(["tuned"], tuned)["tuned"] is tuned
    with pytest.raises(ValueError, match="tuned"):
        compare.make_rows(["tuned"])
    with pytest.raises(ValueError, match="kalman"):
        compare.make_rows(["kalman"])


def test_verdict_paired():
    conv = np.ones(4, bool)
    v = compare._verdict(
        {
            "a": (np.array([40.0, 50, 60, 70]), conv),
            "b": (np.array([20.0, 30, 35, 45]), conv),
            "c": (np.array([100.0, 100, 100, 100]), np.zeros(4, bool)),
        },
        300,
    )
    assert v.first == "b" and v.onset == 300 and v.tied_with == ()
    assert v.median_delay == pytest.approx(32.5)
    assert v.others["a"].paired_median_difference == pytest.approx(22.5)
    assert v.others["a"].fraction_best_earlier == 1.0
    assert v.others["c"] == compare.PairedDelay(None, None, None)  # never converged with b
    assert list(v.others) == ["a", "c"]  # best first


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_tiny_run_every_filter_kind():
    rows = {name: (f, f.default_params()) for name, f in
            (("ukf-full", UKF()), ("ekf", EKF()), ("imm", IMM()))}  # fmt: skip
    rows.update(compare.make_rows(["ct-ukf", "mixed-imm", "clairvoyant", "turn-bound"]))
    c = compare.run(
        rows,
        cases=("scenario2", "family"),
        family=families.get_family("paper", 320, jnp.float64),
        family_name="paper",
        runs=2,
        num_samples=320,
        at=(310, 400),
        progress=False,
    )
    assert isinstance(c, compare.Comparison) and c.at == (310,)
    assert c.filters == {"ukf-full": "ukf", "ekf": "ekf", "imm": "imm", "ct-ukf": "ct_ukf",
                         "mixed-imm": "mixed_imm", "clairvoyant": "ukf",
                         "turn-bound": "known_turn_ukf"}  # fmt: skip
    assert c.matched_check is None and c.scenario2_verdict.first in rows
    for case in ("scenario2", "family"):
        assert c.cases[case].gaps and list(c.cases[case].rows) == list(rows)
        for name, r in c.cases[case].rows.items():
            assert r.name == name and r.metrics.nonfinite == 0
            assert r.rmse_at[0].sample == 310 and r.rmse_at[0].position_m > 0
            assert r.position_rmse.shape == (320,) and r.values.shape == (2,)
            # The row's RMSE at 310 is its per-sample RMSE there; the ratio is to the bound.
            assert r.rmse_at[0].position_m == r.position_rmse[309]
            assert r.rmse_at[0].position_ratio == pytest.approx(
                r.position_rmse[309] / c.cases[case].bound.position[309], rel=1e-12
            )
            assert r.convergence["mean"] == pytest.approx(np.mean(r.values), rel=1e-12)
            assert isinstance(r.metrics, stats.MemberMetrics)
    assert c.cases["scenario2"].rows["ekf"].measure == "sample"
    fam = c.cases["family"].rows
    assert fam["ukf-full"].measure == "delay"
    assert fam["clairvoyant"].gap_closed == pytest.approx(1.0)
    assert fam["ukf-full"].gap_closed == pytest.approx(0.0)

"""The comparison experiment (jaxtma.experiments.compare): the paired verdict on hand-made delays, and a
tiny run of every filter kind."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import families
from jaxtma.experiments import compare
from jaxtma.filters import EKF, IMM, UKF


def test_scenario2_verdict_paired():
    conv = np.ones(4, bool)

    def res(samples, converged=conv):
        return dict(
            convergence_measure="sample",
            _values=np.asarray(samples, float),
            _conv=np.asarray(converged),
        )

    v = compare._scenario2_verdict(
        {
            "a": res([340, 350, 360, 370]),
            "b": res([320, 330, 335, 345]),
            "c": res([400, 400, 400, 400], np.zeros(4, bool)),
        },
        300,
    )
    assert v["first"] == "b"
    assert v["median_delay"] == pytest.approx(32.5)
    assert v["others"]["a"]["paired_median_difference"] == pytest.approx(22.5)
    assert v["others"]["a"]["fraction_best_earlier"] == 1.0
    assert v["others"]["c"]["median_delay"] is None
    assert "b converges first" in v["text"]


def test_tiny_run_every_filter_kind(tmp_path):
    rows = {name: (f, f.default_params()) for name, f in
            (("ukf-full", UKF()), ("ekf", EKF()), ("imm", IMM()))}  # fmt: skip
    bound = UKF(gate_source="truth", truth_margin=2)
    rows["clairvoyant"] = (bound, bound.make_params(fudge=1000.0, sigma_w=0.015))
    text, report = compare.run(
        rows,
        cases=("scenario2", "family"),
        family=families.get_family("paper", 320, jnp.float64),
        family_name="paper",
        runs=2,
        num_samples=320,
        at=(310,),
        progress=False,
    )
    assert "family paper" in text and "Scenario 2: " in text
    for case in ("scenario2", "family"):
        for name in rows:
            r = report["cases"][case]["filters"][name]
            assert r["nonfinite"] == 0 and r["rmse_at"]["310"]["position_m"] > 0
    assert report["settings"]["filters"] == {
        "ukf-full": "ukf", "ekf": "ekf", "imm": "imm", "clairvoyant": "ukf"
    }  # fmt: skip
    fam = report["cases"]["family"]["filters"]
    assert fam["clairvoyant"]["gap_closed"] == pytest.approx(1.0)
    assert fam["ukf-full"]["gap_closed"] == pytest.approx(0.0)

"""Tests of jaxtma.families.mixture: the pick, the bitwise component draws, validation."""

import jax
import numpy as np
import pytest

from jaxtma import families

jax.config.update("jax_enable_x64", True)


def _draw(family, n=512, seed=3):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return jax.tree.map(np.asarray, jax.vmap(family)(keys))


def _rows_equal(a, b):
    """Per key: every leaf of ``a`` equals ``b``'s, bit for bit."""
    eq = [np.all((x == y).reshape(len(x), -1), axis=1) for x, y in zip(a, b, strict=True)]
    return np.all(eq, axis=0)


def test_one_component_mixture_is_the_component():
    two_leg = families.resolve("two_leg")
    got, want = _draw(families.Mixture((two_leg,))), _draw(two_leg)
    assert _rows_equal(got, want).all()


def test_each_key_draws_exactly_its_components_scenario_in_the_stated_shares():
    a, b = families.resolve("two_leg"), families.resolve("zigzag")
    n = 4000
    for weights, share in ((None, 0.5), ((9.0, 1.0), 0.9)):
        mix = families.Mixture((a, b), weights).validate()
        got, da, db = _draw(mix, n), _draw(a, n), _draw(b, n)
        from_a, from_b = _rows_equal(got, da), _rows_equal(got, db)
        # Every row is one component's own draw from the same key (the two never coincide).
        assert np.all(from_a ^ from_b)
        # Binomial share within 4 standard errors.
        assert abs(from_a.mean() - share) < 4 * np.sqrt(share * (1 - share) / n)
        assert mix.probabilities == pytest.approx((share, 1 - share))


def test_resolve_joins_names_with_plus_and_keeps_the_run_length():
    mix = families.resolve("two_leg+zigzag", num_samples=400)
    assert isinstance(mix, families.Mixture)
    assert mix.samples == 400 and [c.samples for c in mix.components] == [400, 400]
    assert mix.random_acceleration is False
    assert "two_leg 50 %" in mix.description and "zigzag 50 %" in mix.description
    hash(mix)


@pytest.mark.parametrize(
    "text, message",
    [("two_leg+", "empty name"), ("two_leg+no_such", "no_such"), ("+zigzag", "empty name")],
)
def test_resolve_refuses_bad_mixtures_naming_the_part(text, message):
    with pytest.raises(ValueError, match=message):
        families.resolve(text)


def test_validate_names_the_field():
    a = families.resolve("two_leg")
    b = families.resolve("zigzag", num_samples=400)
    for mix, field in (
        (families.Mixture(()), "components"),
        (families.Mixture((a, 3)), r"components\[1\]"),
        (families.Mixture((a, a), (1.0,)), "weights"),
        (families.Mixture((a, a), (1.0, 0.0)), r"weights\[1\]"),
        (families.Mixture((a, a), (1.0, float("nan"))), r"weights\[1\]"),
        (families.Mixture((a, b)), "run lengths"),
    ):
        with pytest.raises(ValueError, match=field):
            mix.validate()


@pytest.mark.slow  # ~18 s (the CLI mixture test stays): the default run under 10 min
def test_montecarlo_runs_a_mixture():
    from jaxtma import montecarlo
    from jaxtma.filters import UKF

    filt = UKF()
    mix = families.resolve("two_leg+zigzag", num_samples=60)
    assert mix.max_samples is None
    res = montecarlo.run(jax.random.PRNGKey(0), mix, filt, filt.default_params(), 60, 8)
    assert res.maneuvering.shape == (8,)
    for leaf in jax.tree.leaves(res.summary):
        assert leaf.shape[:2] == (1, 8)
        assert np.all(np.isfinite(leaf.astype(float)))


def test_cli_mc_takes_a_mixture(tmp_path, capsys):
    import json

    from jaxtma import cli

    out = tmp_path / "mc.json"
    argv = ["mc", "--family", "two_leg+zigzag", "--runs", "8", "--samples", "60"]
    assert cli.main([*argv, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert "two_leg+zigzag" in json.dumps(doc)
    assert cli.main(["mc", "--family", "two_leg+nothing", "--runs", "8"]) == 2
    assert "nothing" in capsys.readouterr().err

"""Tests of jaxtma.filters.mixed_imm: the unequal-dimension mixing against a numpy implementation
of the augmentation scheme, reductions to the single-model filters (the CV UKF and the CT-UKF),
mode probabilities on scenario 2's turn, float32, the engine and validation."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxtma import families, montecarlo, scenario
from jaxtma.filters import CTUKF, IMM, UKF, MixedIMM, mixed_imm
from jaxtma.filters.imm import transition_matrix

T = 340


def _np_mix(mu, Pi, xs, Ps, var):
    """Augment each 6-state estimate with omega = 0 of variance ``var``, mix in 7 states (Blom &
    Bar-Shalom), and project each target mode back onto its own dimension."""
    M = len(mu)
    X, PP = [], []
    for x, P in zip(xs, Ps, strict=True):
        if len(x) == 6:
            x = np.append(x, 0.0)
            P = scipy.linalg.block_diag(P, var)
        X.append(x)
        PP.append(P)
    c = np.array([sum(mu[i] * Pi[i, j] for i in range(M)) for j in range(M)])
    out_x, out_P = [], []
    for j in range(M):
        wij = [mu[i] * Pi[i, j] / c[j] for i in range(M)]
        x0 = sum(wij[i] * X[i] for i in range(M))
        P0 = sum(wij[i] * (PP[i] + np.outer(X[i] - x0, X[i] - x0)) for i in range(M))
        n = len(xs[j])
        out_x.append(x0[:n])
        out_P.append(P0[:n, :n])
    return c, out_x, out_P


def _random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


@pytest.mark.parametrize("modes", [2, 3])
def test_mixing_matches_numpy_augmentation(modes):
    rng = np.random.default_rng(modes)
    dims = mixed_imm.mode_dims(modes)
    assert dims == (6, 7, 6)[:modes]
    xs = [rng.normal(0, 10, n) for n in dims]
    Ps = [_random_spd(rng, n) for n in dims]
    mu = rng.dirichlet(np.ones(modes))
    rates = rng.uniform(0.01, 0.5, (modes, modes))
    np.fill_diagonal(rates, 0.0)
    Pi = np.asarray(transition_matrix(jnp.asarray(rates), 1.3))
    var = 0.02**2
    c, x0, P0 = jax.jit(mixed_imm.mix)(
        jnp.asarray(mu), jnp.asarray(Pi), tuple(map(jnp.asarray, xs)),
        tuple(map(jnp.asarray, Ps)), var,
    )  # fmt: skip
    c_ref, x_ref, P_ref = _np_mix(mu, Pi, xs, Ps, var)
    np.testing.assert_allclose(np.asarray(c), c_ref, rtol=1e-13)
    for j, n in enumerate(dims):
        chex.assert_shape((x0[j], P0[j]), ((n,), (n, n)))
        np.testing.assert_allclose(np.asarray(x0[j]), x_ref[j], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(P0[j]), P_ref[j], rtol=1e-12, atol=1e-12)
    # A CV mode's mixed estimate is the marginal: the augmentation variance does not reach it;
    # the CT mode's omega variance does.
    _, x1, P1 = mixed_imm.mix(jnp.asarray(mu), jnp.asarray(Pi), tuple(map(jnp.asarray, xs)),
                              tuple(map(jnp.asarray, Ps)), 4 * var)  # fmt: skip
    np.testing.assert_allclose(np.asarray(P1[0]), np.asarray(P0[0]), rtol=1e-14)
    assert float(P1[1][6, 6]) > float(P0[1][6, 6])


def test_rates_and_initial_probabilities():
    rates = dict(rate_cv_ct=0.1, rate_ct_cv=0.2, rate_cv_high=0.3, rate_high_cv=0.4,
                 rate_ct_high=0.5, rate_high_ct=0.6)  # fmt: skip
    p = MixedIMM(modes=3).make_params(
        **rates, initial_ct_probability=0.2, initial_high_probability=0.3
    )
    rates = np.asarray(mixed_imm.rates_of(p, 3))
    np.testing.assert_allclose(rates, [[0, 0.1, 0.3], [0.2, 0, 0.5], [0.4, 0.6, 0]], rtol=1e-15)
    np.testing.assert_allclose(np.asarray(mixed_imm.initial_probabilities_of(p, 3)),
                               [0.5, 0.2, 0.3], rtol=1e-15)  # fmt: skip
    generator = rates - np.diag(rates.sum(axis=1))
    Pi = np.asarray(transition_matrix(mixed_imm.rates_of(p, 3), 2.0))
    np.testing.assert_allclose(Pi, scipy.linalg.expm(2.0 * generator), rtol=1e-12)
    rates2 = np.asarray(mixed_imm.rates_of(p, 2))
    np.testing.assert_allclose(rates2, [[0, 0.1], [0.2, 0]], rtol=1e-15)


@pytest.fixture(scope="module")
def meas2():
    _, meas = scenario.simulate(jax.random.PRNGKey(5), scenario.scenario2(), T)
    return meas._replace(z=meas.z.at[150:152].set(jnp.nan))


def test_reduces_to_the_cv_ukf_when_ct_is_unreachable(meas2):
    """CT mode unreachable (switching rate and initial probability 1e-12, and so noisy that
    its likelihood on the straight legs never makes up for that): the output is the quiet CV
    mode, i.e. the UKF without detector, to ~1e-12 times the modes' disagreement."""
    filt = MixedIMM()
    p = filt.make_params(rate_cv_ct=1e-12, initial_ct_probability=1e-12, sigma_w_ct=50.0)
    meas = jax.tree_util.tree_map(lambda a: a[:295], meas2)  # the straight part
    est, info, modes, _ = jax.jit(filt.run_with_modes)(p, meas)
    u = UKF(detector="off")
    ref, ref_info = jax.jit(u.run)(u.default_params(), meas)
    assert float(np.max(np.asarray(modes.probabilities)[:, 1])) < 1e-8
    np.testing.assert_allclose(np.asarray(est.x), np.asarray(ref.x), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(np.asarray(est.P), np.asarray(ref.P), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(info.fused), np.asarray(ref_info.fused))


def test_reduces_to_the_ct_ukf_when_cv_is_unreachable(meas2):
    """CV mode unreachable (and too noisy to win it back): the output is the CT mode, i.e. the
    CT-UKF without detector with the CT mode's noise (the turn included)."""
    filt = MixedIMM()
    p = filt.make_params(rate_ct_cv=1e-12, initial_ct_probability=1.0 - 1e-12, sigma_w=50.0)
    est, _, modes, turn = jax.jit(filt.run_with_modes)(p, meas2)
    ct = CTUKF(detector="off")
    pc = ct.make_params(sigma_w=float(p.sigma_w_ct), sigma_omega_deg_s2=0.3)
    ref, _, ref_turn = jax.jit(ct.run_with_turn)(pc, meas2)
    assert float(np.min(np.asarray(modes.probabilities)[1:, 1])) > 1 - 1e-8
    np.testing.assert_allclose(np.asarray(est.x), np.asarray(ref.x), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(np.asarray(est.P), np.asarray(ref.P), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(turn.omega_ct), np.asarray(ref_turn.omega),
                               rtol=1e-8, atol=1e-10)  # fmt: skip


@pytest.mark.parametrize("modes", [2, 3])
def test_ct_mode_wakes_in_scenario2_turn(meas2, modes):
    filt = MixedIMM(modes=modes)
    est, info, mi, turn = jax.jit(filt.run_with_modes)(filt.default_params(), meas2)
    mu = np.asarray(mi.probabilities)
    chex.assert_shape(est.x, (T, 6))
    chex.assert_shape(est.P, (T, 6, 6))
    chex.assert_shape(mu, (T, modes))
    chex.assert_tree_all_finite((est, info, mi, turn))
    np.testing.assert_allclose(mu.sum(axis=1), 1.0, atol=1e-12)
    # Untuned defaults: the CT mode stays low on the straight legs and wakes in the turn
    # (samples 300-312; its probability peaks some samples later).
    assert np.mean(mu[99:290, 1]) < 0.3
    assert np.max(mu[300:330, 1]) > max(0.5, np.max(mu[99:290, 1]) + 0.2)
    assert np.max(np.degrees(np.asarray(turn.omega_ct))[300:330]) > 1.5
    np.testing.assert_allclose(np.asarray(info.gate)[1:], 1.0 - mu[1:, 0], atol=1e-15)
    # Not fused: predicted through with the Markov chain alone.
    np.testing.assert_array_equal(np.asarray(mi.log_likelihood)[150:152], 0.0)
    assert np.all(np.linalg.eigvalsh(np.asarray(est.P)[1:]) > 0)


def test_float32_smoke_and_protocol():
    scen = scenario.scenario2(dtype=jnp.float32)
    _, meas = scenario.simulate(jax.random.PRNGKey(3), scen, 60)
    for filt in (MixedIMM(), MixedIMM(modes=3)):
        est, info = jax.jit(filt.run)(filt.default_params(jnp.float32), meas)
        chex.assert_type(est.x, jnp.float32)
        chex.assert_tree_all_finite((est, info))
    filt = MixedIMM()
    p = filt.default_params()
    m64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), meas)
    state = filt.init(p, jnp.float64)
    step = jax.jit(filt.step)
    xs = []
    for k in range(30):
        state, (e, _) = step(p, state, (m64.time[k], m64.z[k], m64.observer_position[k]))
        xs.append(e.x)
    ref, _ = jax.jit(filt.run)(p, jax.tree_util.tree_map(lambda a: a[:30], m64))
    np.testing.assert_allclose(np.stack(xs), np.asarray(ref.x), rtol=1e-12, atol=1e-12)
    assert filt != IMM() and filt.kind == "mixed_imm"
    assert "rate_cv_high" not in filt.search_names
    assert "rate_cv_high" in MixedIMM(modes=3).search_names
    # The sensor's noise and the unscented spread stay where the user set them.
    assert not {"alpha", "sigma_range_m", "sigma_bearing_deg"} & set(MixedIMM(modes=3).search_names)
    assert {filt.schema.field(n).key for n in filt.search_names} == set(filt.search_names)


def test_validation():
    with pytest.raises(ValueError, match="modes = 4"):
        MixedIMM(modes=4).validate()
    with pytest.raises(ValueError, match="initial_ct_probability \\+ initial_high_probability"):
        MixedIMM(modes=3).make_params(initial_ct_probability=0.6, initial_high_probability=0.5)
    MixedIMM().make_params(initial_ct_probability=0.6, initial_high_probability=0.5)
    with pytest.raises(ValueError, match="omega_augment_std_deg_s"):
        MixedIMM().make_params(omega_augment_std_deg_s=0.0)
    _, meas = scenario.simulate(jax.random.PRNGKey(0), scenario.scenario1(), 20)
    with pytest.raises(ValueError, match=r"params must be MixedIMMParams for MixedIMM\(\)"):
        MixedIMM().run(IMM().default_params(), meas)
    with pytest.raises(ValueError, match="gates: the mixed IMM has no gate"):
        MixedIMM().run(MixedIMM().default_params(), meas, jnp.zeros(20))


@pytest.mark.slow
def test_monte_carlo_engine_runs_the_turn_filters():
    for filt in (MixedIMM(), CTUKF()):
        res = montecarlo.run(
            jax.random.PRNGKey(0), families.scenario1, filt, None, num_samples=60, num_runs=2,
            progress=False,
        )  # fmt: skip
        assert res.filter == filt
        assert np.all(np.asarray(res.summary.nonfinite) == 0)
        assert np.all(np.isfinite(np.asarray(res.summary.position_rmse)))


def test_search_axes_of_the_turn_filters():
    """Both filters' search keys are valid axes of tune.search (log where they span decades)."""
    from jaxtma import tune

    for filt in (MixedIMM(), MixedIMM(modes=3), CTUKF()):
        axes = {a.key: a for a in tune.search_axes(filt)}
        assert set(axes) == set(filt.search_names)
        key = "sigma_omega_deg_s2" if filt == CTUKF() else "sigma_omega_ct_deg_s2"
        assert axes[key].log
        assert all(a.low < a.high for a in axes.values())
    assert "rate_ct_high" in {a.key for a in tune.search_axes(MixedIMM(modes=3))}

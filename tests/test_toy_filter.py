"""A filter added from outside the package (README, "Adding a filter"): one class and one schema,
defined here, run through montecarlo.run, tune.search and ``jaxtma mc`` with no change elsewhere.

The toy is a constant-velocity linear Kalman filter on the converted Cartesian position (no
detector), built from the scaffold's pieces; its estimates are checked against a numpy Kalman
filter, so the test can fail on more than plumbing."""

from __future__ import annotations

import json
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtma import cli, detect, families, montecarlo, params, scenario, tune
from jaxtma._checks import Option, Options
from jaxtma.filters import FILTER_CLASSES, base, drivers, register, scaffold

T = 40


class ToyParams(NamedTuple):
    sigma_w: jax.Array
    sigma_range: jax.Array
    sigma_bearing: jax.Array
    sigma_elevation: jax.Array


SCHEMA = params.Schema(
    ToyParams,
    (
        params.Field("sigma_w", "sigma_w", 0.04, 0.0, 1e3, "m/s^2", low_open=True, scale="log",
                     search=(0.005, 0.2), help="white-acceleration std"),
        params.Field("sigma_range", "sigma_range_m", 10.0, 0.01, 1e4, "m"),
        params.Field("sigma_bearing", "sigma_bearing_deg", 0.33, 0.001, 30.0, "deg",
                     degrees=True),
        params.Field("sigma_elevation", "sigma_elevation_deg", 0.33, 0.001, 30.0, "deg",
                     degrees=True),
    ),
)  # fmt: skip


class ToyConfig(NamedTuple):
    velocity_scale: int = 1


class ToyState(NamedTuple):
    x: jax.Array
    P: jax.Array
    track: scaffold.TrackState


@base.value_semantics
class Toy(ToyConfig, drivers.ReferenceFilter):
    """CV Kalman filter on the converted position: the two-point start, then linear updates."""

    __slots__ = ()
    kind = "toy"
    schema = SCHEMA
    config_options = Options(
        (Option("velocity_scale", 1, low=1, high=1, help="toy: a static field (only 1)"),)
    )
    tuned_names = ("sigma_w",)

    def init(self, params, dtype):
        return ToyState(jnp.array(scaffold.PLACEHOLDER_STATE, dtype), jnp.eye(6, dtype=dtype),
                        scaffold.initial_track(dtype))  # fmt: skip

    def step(self, params, state, inputs):
        time, z, observer = inputs[:3]
        dtype = state.x.dtype
        tr = scaffold.begin_track(
            state.track, time, z, observer, scaffold.measurement_noise(params)
        )
        x = jnp.where(tr.running, state.x, jnp.array(scaffold.PLACEHOLDER_STATE, dtype))
        P = jnp.where(tr.running, state.P, jnp.eye(6, dtype=dtype))
        one = jnp.ones((), dtype)
        x_pred, P_pred = scaffold.predict(x, P, tr.dt, tr.displacement, params.sigma_w, one)
        H = jnp.zeros((3, 6), dtype).at[:, 3:].set(jnp.eye(3, dtype=dtype))
        S = scaffold.symmetrise(H @ P_pred @ H.T + tr.position_cov)
        K = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(S, lower=True), H @ P_pred).T
        nu = tr.position - x_pred[3:]
        P_upd, repaired = scaffold.covariance_update(P_pred, K, S, H, tr.position_cov)
        x_new = jnp.where(tr.fused, x_pred + K @ nu, x_pred)
        P_new = jnp.where(tr.fused, P_upd, P_pred)
        x_new = jnp.where(tr.initialising, tr.x_init, jnp.where(tr.running, x_new, state.x))
        P_new = jnp.where(tr.initialising, tr.P_init, jnp.where(tr.running, P_new, state.P))
        nis = jnp.where(tr.fused, detect.nis(nu, S, "full"), jnp.zeros((), dtype))
        track = scaffold.advance_track(state.track, tr, time, observer)
        out = scaffold.step_outputs(
            track.stage == 2, tr.fused, x_new, P_new, nu, S, nis, nis, jnp.zeros((), dtype),
            tr.fused & repaired,
        )  # fmt: skip
        return ToyState(x_new, P_new, track), out

    def run(self, params, measurements, gates=None):
        if gates is not None:
            raise ValueError("gates: the toy has no gate; allowed None")
        base.validate_measurements(measurements)
        dtype = measurements.z.dtype
        params = drivers.cast_params(params, dtype)
        return drivers.scan_filter(
            lambda s, i: self.step(params, s, i), self.init(params, dtype), measurements
        )


@pytest.fixture
def registered():
    """``Toy`` registered the way a user registers a filter, and removed afterwards."""
    assert register(Toy) is Toy and Toy in FILTER_CLASSES
    yield Toy
    FILTER_CLASSES.remove(Toy)


def test_toy_is_a_kalman_filter():
    # Independent numpy reference: the same two-point start, then the textbook CV filter on
    # the converted positions with the converted covariance.
    _, meas = scenario.simulate(jax.random.PRNGKey(4), scenario.scenario1(), T)
    p = Toy().default_params()
    est, info = jax.jit(Toy().run)(p, meas)
    Rm = np.asarray(scaffold.measurement_noise(p))
    x, P = np.asarray(est.x[1]), np.asarray(est.P[1])
    H = np.hstack([np.zeros((3, 3)), np.eye(3)])
    for k in range(2, T):
        dt = float(meas.time[k] - meas.time[k - 1])
        d = np.asarray(meas.observer_position[k] - meas.observer_position[k - 1])
        Phi = np.eye(6)
        Phi[3:, :3] = dt * np.eye(3)
        G = np.vstack([dt * np.eye(3), 0.5 * dt**2 * np.eye(3)])
        x, P = Phi @ x - np.concatenate([np.zeros(3), d]), Phi @ P @ Phi.T
        P = P + float(p.sigma_w) ** 2 * G @ G.T
        r, Pr = scaffold.polar_to_cartesian_with_cov(meas.z[k], jnp.asarray(Rm))
        S = H @ P @ H.T + np.asarray(Pr)
        K = P @ H.T @ np.linalg.inv(S)
        x, P = x + K @ (np.asarray(r) - H @ x), P - K @ S @ K.T
    # float64 throughout; 1e-8 relative covers the two paths' different operation order.
    np.testing.assert_allclose(np.asarray(est.x[-1]), x, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(est.P[-1]), P, rtol=1e-6, atol=1e-8)
    assert bool(info.fused[2:].all()) and not bool(info.fused[:2].any())


@pytest.mark.slow  # over 30 s on 2 cores: the default run stays under 10 min
def test_toy_through_montecarlo_and_search():
    family = families.get_family("paper", T)
    bank = params.make_bank(Toy(), {"sigma_w": [0.02, 0.08]})
    res = montecarlo.run(jax.random.PRNGKey(0), family, Toy(), bank, T, 8, block_size=4,
                         progress=False)  # fmt: skip
    assert res.filter == Toy() and res.summary.position_rmse.shape == (2, 8)
    assert np.all(np.isfinite(res.summary.position_rmse))
    # More process noise, a noisier track on the quiet trajectories: the bank really ran.
    assert not np.array_equal(res.summary.position_rmse[0], res.summary.position_rmse[1])
    found = tune.search([Toy()], family, num_samples=T, points=2, global_runs=2, top=1,
                        steps=1, refine_runs=2, selection_runs=2, progress=False)  # fmt: skip
    assert found.best.filter == Toy() and isinstance(found.best.params, ToyParams)
    assert SCHEMA.field("sigma_w").check(float(found.best.params.sigma_w)) > 0


def test_toy_through_the_cli(registered, tmp_path, capsys):
    path = tmp_path / "mc.json"
    rc = cli.main(["mc", "--filter", "toy", "--family", "paper", "--runs", "4", "--samples",
                   str(T), "--bank", "sigma_w=0.02,0.08", "--block-size", "4", "--velocity-scale",
                   "1", "--json", str(path), "--no-progress"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    data = json.loads(path.read_text())
    assert "toy" in json.dumps(data)
    # The option rows are the toy's: a value outside them is refused with exit code 2.
    assert cli.main(["mc", "--filter", "toy", "--velocity-scale", "2", "--runs", "2"]) == 2
    assert "velocity_scale = 2 is out of range" in capsys.readouterr().err
    # Unregistered, the name is unknown to the CLI.
    FILTER_CLASSES.remove(Toy)
    with pytest.raises(SystemExit):
        cli.main(["mc", "--filter", "toy"])
    FILTER_CLASSES.append(Toy)

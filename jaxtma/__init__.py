"""jaxtma: batched, differentiable UKF target motion analysis for AUVs, in JAX.

Implements "Target Tracking in Autonomous Underwater Vehicle" (UKF with range, bearing and
elevation measurements, sliding-window NIS manoeuvre detection and process-noise inflation) as
pure JAX functions: simulate, filter, measure convergence, batch, tune.
"""

from jaxtma import detect, geometry, metrics, models, montecarlo, scenario, ukf
from jaxtma.metrics import BOUNDS, Convergence, Errors, convergence, errors, soft_convergence
from jaxtma.params import FilterConfig, FilterParams, make_params
from jaxtma.scenario import (
    Measurements,
    Scenario,
    Truth,
    make_scenario,
    scenario1,
    scenario2,
    simulate,
)
from jaxtma.ukf import Estimates, FilterState, StepInfo, run_filter

__version__ = "0.1.0"

__all__ = [
    "BOUNDS",
    "Convergence",
    "Errors",
    "Estimates",
    "FilterConfig",
    "FilterParams",
    "FilterState",
    "Measurements",
    "Scenario",
    "StepInfo",
    "Truth",
    "convergence",
    "detect",
    "errors",
    "geometry",
    "make_params",
    "make_scenario",
    "metrics",
    "models",
    "montecarlo",
    "run_filter",
    "scenario",
    "scenario1",
    "scenario2",
    "simulate",
    "soft_convergence",
    "ukf",
]

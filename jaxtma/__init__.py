"""jaxtma: batched, differentiable target motion analysis for AUVs, in JAX.

Implements "Target Tracking in Autonomous Underwater Vehicle" (UKF with range, bearing and
elevation measurements, sliding-window NIS manoeuvre detection and process-noise inflation) as
pure JAX functions: simulate, filter, measure convergence, batch, tune, compare.

Filters are values (:mod:`jaxtma.filters`: :class:`UKF`, :class:`EKF`, :class:`IMM`, the
coordinated-turn :class:`CTUKF` and :class:`MixedIMM`, :class:`Vmapped`) that the drivers
receive (:func:`jaxtma.montecarlo.run`, :mod:`jaxtma.tune`, and the experiments of
:mod:`jaxtma.experiments`, which the library never imports); their tunable parameters are array
leaves described by one schema per filter (:mod:`jaxtma.params`).
"""

from jaxtma import (
    consistency,
    crlb,
    detect,
    experiments,
    families,
    filters,
    geometry,
    io,
    metrics,
    models,
    montecarlo,
    params,
    scenario,
    stats,
    summary,
    tune,
)
from jaxtma.crlb import Bound, posterior_crlb
from jaxtma.detect import FilterConfig
from jaxtma.filters import CTUKF, EKF, IMM, UKF, Estimates, MixedIMM, StepInfo, Vmapped
from jaxtma.filters.ukf import run_filter
from jaxtma.io import LogError, load_params, load_preset, read_log, save_params, write_track
from jaxtma.metrics import BOUNDS, Convergence, Errors, convergence, errors, soft_convergence
from jaxtma.montecarlo import BankResult, run
from jaxtma.params import (
    CTParams,
    FilterParams,
    IMMParams,
    MixedIMMParams,
    make_bank,
    make_params,
)
from jaxtma.scenario import (
    Measurements,
    Scenario,
    Truth,
    make_scenario,
    scenario1,
    scenario2,
    simulate,
)
from jaxtma.stats import censored_percentile, summarise_bank
from jaxtma.summary import TrajectorySummary, summarise

__version__ = "0.4.5"

__all__ = [
    "BOUNDS",
    "BankResult",
    "Bound",
    "CTParams",
    "CTUKF",
    "Convergence",
    "EKF",
    "Errors",
    "Estimates",
    "FilterConfig",
    "FilterParams",
    "IMM",
    "IMMParams",
    "LogError",
    "Measurements",
    "MixedIMM",
    "MixedIMMParams",
    "Scenario",
    "StepInfo",
    "TrajectorySummary",
    "Truth",
    "UKF",
    "Vmapped",
    "censored_percentile",
    "consistency",
    "convergence",
    "crlb",
    "detect",
    "errors",
    "experiments",
    "families",
    "filters",
    "geometry",
    "io",
    "load_params",
    "load_preset",
    "make_bank",
    "make_params",
    "make_scenario",
    "metrics",
    "models",
    "montecarlo",
    "params",
    "posterior_crlb",
    "read_log",
    "run",
    "run_filter",
    "save_params",
    "scenario",
    "scenario1",
    "scenario2",
    "simulate",
    "soft_convergence",
    "stats",
    "summarise",
    "summarise_bank",
    "summary",
    "tune",
    "write_track",
]

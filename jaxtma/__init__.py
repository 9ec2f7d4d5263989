"""jaxtma: batched, differentiable UKF target motion analysis for AUVs, in JAX.

Implements "Target Tracking in Autonomous Underwater Vehicle" (UKF with range, bearing and
elevation measurements, sliding-window NIS manoeuvre detection and process-noise inflation) as
pure JAX functions: simulate, filter, measure convergence, batch, tune, compare.

Modules (one concept each): ``geometry``, ``scenario``, ``families``, ``models``, ``params``,
``detect``, ``ukf``, ``fast`` (batch-last kernels), ``ekf``, ``imm``, ``metrics``, ``summary``,
``montecarlo``, ``crlb``, ``consistency``, ``tune``, ``io``, ``plots``, ``paper``, ``cli``.
"""

# ekf and imm register themselves with the Monte Carlo engine's filter registry on import.
from jaxtma import (
    consistency,
    crlb,
    detect,
    ekf,
    families,
    fast,
    geometry,
    imm,
    io,
    metrics,
    models,
    montecarlo,
    scenario,
    summary,
    tune,
    ukf,
)
from jaxtma.crlb import Bound, posterior_crlb
from jaxtma.imm import IMMParams, make_imm_params, run_imm
from jaxtma.io import LogError, load_params, read_log, save_params, write_track
from jaxtma.metrics import BOUNDS, Convergence, Errors, convergence, errors, soft_convergence
from jaxtma.montecarlo import BankResult, censored_percentile, make_bank, run, summarise_bank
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
from jaxtma.summary import TrajectorySummary, summarise
from jaxtma.ukf import Estimates, FilterState, StepInfo, run_filter

__version__ = "0.1.0"

__all__ = [
    "BOUNDS",
    "BankResult",
    "Bound",
    "Convergence",
    "Errors",
    "Estimates",
    "FilterConfig",
    "FilterParams",
    "FilterState",
    "IMMParams",
    "LogError",
    "Measurements",
    "Scenario",
    "StepInfo",
    "TrajectorySummary",
    "Truth",
    "censored_percentile",
    "consistency",
    "convergence",
    "crlb",
    "detect",
    "ekf",
    "errors",
    "families",
    "fast",
    "geometry",
    "imm",
    "io",
    "load_params",
    "make_bank",
    "make_imm_params",
    "make_params",
    "make_scenario",
    "metrics",
    "models",
    "montecarlo",
    "posterior_crlb",
    "read_log",
    "run",
    "run_filter",
    "run_imm",
    "save_params",
    "scenario",
    "scenario1",
    "scenario2",
    "simulate",
    "soft_convergence",
    "summarise",
    "summarise_bank",
    "summary",
    "tune",
    "ukf",
    "write_track",
]

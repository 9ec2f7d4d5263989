"""The experiments: studies built on the library, which the library never imports.

* :mod:`jaxtma.experiments.paper`: the paper's scenarios 1 and 2, single run and Monte Carlo
  (``jaxtma paper``).
* :mod:`jaxtma.experiments.compare`: UKF, EKF, IMM and the clairvoyant gate against each other
  and the posterior Cramér-Rao bound (``jaxtma compare``).
* :mod:`jaxtma.experiments.tuning_study`: the search over every filter and its held-out
  evaluation against the paper's defaults and the clairvoyant bound (``jaxtma tune``).

They receive filter values and return NamedTuples or JSON-ready dicts; the CLI formats them.
"""

from jaxtma.experiments import compare, paper, tuning_study

__all__ = ["compare", "paper", "tuning_study"]
